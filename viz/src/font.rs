//! The one font every picture is set in: DejaVu Sans, shipped in `assets/fonts/` under
//! the Bitstream Vera licence (`assets/fonts/DejaVuSans-LICENSE.txt`), compiled into the
//! binary so no system font is looked up.

use std::sync::Once;

/// DejaVu Sans (TrueType).
pub static DEJAVU_SANS: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// The family name charts ask plotters for.
pub const FAMILY: &str = "sans-serif";

/// Registers the font with plotters (once per process) under [`FAMILY`], for every style
/// a chart asks for.
pub fn register() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        use plotters::style::FontStyle;
        for style in [
            FontStyle::Normal,
            FontStyle::Bold,
            FontStyle::Italic,
            FontStyle::Oblique,
        ] {
            // The bytes are ours and parse (a test checks): a failure here is a build bug.
            plotters::style::register_font(FAMILY, style, DEJAVU_SANS)
                .unwrap_or_else(|_| panic!("the shipped font does not parse"));
        }
    });
}

/// The font for text written straight onto pixels (GIF captions).
pub fn face() -> ab_glyph::FontRef<'static> {
    ab_glyph::FontRef::try_from_slice(DEJAVU_SANS).expect("the shipped font parses")
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_shipped_font_parses() {
        use ab_glyph::Font as _;
        let f = super::face();
        assert_ne!(f.glyph_id('a').0, 0, "no glyph for 'a'");
        super::register();
    }
}
