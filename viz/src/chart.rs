//! Line charts through plotters: panels stacked over one shared x axis, each with mean
//! lines, a ±std band where a line averages several runs, and dashed reference levels.
//!
//! A [`Chart`] is plain data; [`Chart::png`] and [`Chart::svg`] draw it, [`Chart::write`]
//! picks the format from the file's extension and writes it atomically.

use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::font::{self, FAMILY};

/// Matplotlib's "tab10": distinct, and readable by most colour-blind readers.
pub const PALETTE: [(u8, u8, u8); 10] = [
    (31, 119, 180),
    (214, 39, 40),
    (44, 160, 44),
    (255, 127, 14),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
];

/// The colour of palette entry `i` (wrapping).
pub fn colour(i: usize) -> (u8, u8, u8) {
    PALETTE[i % PALETTE.len()]
}

/// One line: `(x, y, std)` points (a std above 0 draws a band of ±std around the line;
/// non-finite points break the line).
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend entry (none when empty).
    pub name: String,
    pub points: Vec<(f64, f64, f64)>,
    /// Palette index.
    pub colour: usize,
    pub dashed: bool,
    /// Draw a dot at every point (for sparse data such as a sweep's values).
    pub markers: bool,
}

impl Series {
    /// A solid line of `points` with no spread.
    pub fn line(name: impl Into<String>, colour: usize, points: Vec<(f64, f64)>) -> Self {
        Self {
            name: name.into(),
            points: points.into_iter().map(|(x, y)| (x, y, 0.0)).collect(),
            colour,
            dashed: false,
            markers: false,
        }
    }

    pub fn dashed(mut self) -> Self {
        self.dashed = true;
        self
    }

    pub fn with_markers(mut self) -> Self {
        self.markers = true;
        self
    }
}

/// One panel: its lines, its reference levels (dashed horizontal lines with a legend
/// entry, e.g. the expert's return), and its y range (automatic when `None`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Panel {
    pub y_label: String,
    pub series: Vec<Series>,
    pub levels: Vec<(String, f64)>,
    pub y_range: Option<(f64, f64)>,
    /// This panel's own categorical x axis and its label (a sweep draws each swept field
    /// against its own values), instead of the chart's shared one.
    pub x_axis: Option<(String, Vec<String>)>,
}

/// A figure: a title, panels stacked top to bottom over one x axis, and its size in
/// pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub panels: Vec<Panel>,
    pub size: (u32, u32),
}

#[derive(Debug, thiserror::Error)]
pub enum ChartError {
    #[error("cannot draw the chart: {0}")]
    Draw(String),
    #[error("cannot write {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{0}: a chart is written as .png or .svg")]
    Format(PathBuf),
    #[error("the chart has nothing to draw: {0}")]
    Empty(String),
    #[error("a chart of {0}x{1} pixels is too small or too large (64 to 8192 a side)")]
    Size(u32, u32),
}

fn draw_error(e: impl std::fmt::Display) -> ChartError {
    ChartError::Draw(e.to_string())
}

impl Chart {
    /// A chart of `panels` with no categories, `size` pixels.
    pub fn new(title: impl Into<String>, x_label: impl Into<String>, size: (u32, u32)) -> Self {
        Self {
            title: title.into(),
            x_label: x_label.into(),
            panels: Vec::new(),
            size,
        }
    }

    fn check(&self) -> Result<(), ChartError> {
        let (w, h) = self.size;
        if !(64..=8192).contains(&w) || !(64..=8192).contains(&h) {
            return Err(ChartError::Size(w, h));
        }
        if self.panels.is_empty() {
            return Err(ChartError::Empty("no panel".into()));
        }
        // A panel with no finite point (a run whose first round has no return yet) draws
        // its axes only.
        Ok(())
    }

    /// The chart as a PNG file's bytes (RGB, 8 bits a channel).
    pub fn png(&self) -> Result<Vec<u8>, ChartError> {
        self.check()?;
        let (w, h) = self.size;
        let mut rgb = vec![255u8; (w * h * 3) as usize];
        {
            let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
            self.draw(&root)?;
            root.present().map_err(draw_error)?;
        }
        encode_png(&rgb, w, h)
    }

    /// The chart as SVG text (its text stays text).
    pub fn svg(&self) -> Result<String, ChartError> {
        self.check()?;
        let mut out = String::new();
        {
            let root = SVGBackend::with_string(&mut out, self.size).into_drawing_area();
            self.draw(&root)?;
            root.present().map_err(draw_error)?;
        }
        Ok(out)
    }

    /// Writes the chart to `path` as PNG or SVG by its extension, through a temporary
    /// file and a rename (a reader never sees half a picture).
    pub fn write(&self, path: &Path) -> Result<(), ChartError> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        let bytes = match ext.as_deref() {
            Some("png") => self.png()?,
            Some("svg") => self.svg()?.into_bytes(),
            _ => return Err(ChartError::Format(path.to_owned())),
        };
        imitate_durable::write_atomically(path, &bytes).map_err(|source| ChartError::Io {
            path: path.to_owned(),
            source,
        })
    }

    fn x_range(&self) -> (f64, f64) {
        let xs = self
            .panels
            .iter()
            .flat_map(|p| &p.series)
            .flat_map(finite_points)
            .map(|p| p.0);
        let (lo, hi) = min_max(xs).unwrap_or((0.0, 1.0));
        if hi > lo {
            (lo, hi)
        } else {
            (lo - 0.5, lo + 0.5)
        }
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), ChartError> {
        font::register();
        root.fill(&WHITE).map_err(draw_error)?;
        let body = if self.title.is_empty() {
            root.clone()
        } else {
            root.titled(&self.title, (FAMILY, 20)).map_err(draw_error)?
        };
        let areas = body.split_evenly((self.panels.len(), 1));
        let x = self.x_range();
        for (i, (area, panel)) in areas.iter().zip(&self.panels).enumerate() {
            let last = i + 1 == self.panels.len();
            self.draw_panel(area, panel, x, last)?;
        }
        Ok(())
    }

    fn draw_panel<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        panel: &Panel,
        (x0, x1): (f64, f64),
        last: bool,
    ) -> Result<(), ChartError> {
        let (y0, y1) = panel.y_range.unwrap_or_else(|| auto_range(panel));
        let (x_label, categories, (x0, x1), last) = match &panel.x_axis {
            Some((label, c)) => (
                label.as_str(),
                Some(c.clone()),
                (-0.5, c.len().max(1) as f64 - 0.5),
                true,
            ),
            None => (self.x_label.as_str(), None, (x0, x1), last),
        };
        let mut chart = ChartBuilder::on(area)
            .margin(12)
            .margin_right(24)
            .x_label_area_size(if last { 44 } else { 28 })
            .y_label_area_size(70)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(draw_error)?;
        let n_categories = categories.as_ref().map(Vec::len);
        let x_format = move |x: &f64| match &categories {
            Some(c) => {
                let i = x.round();
                if (x - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < c.len() {
                    c[i as usize].clone()
                } else {
                    String::new()
                }
            }
            None => number(*x),
        };
        let y_format = |y: &f64| number(*y);
        let mut mesh = chart.configure_mesh();
        mesh.y_desc(&panel.y_label)
            .label_style((FAMILY, 13))
            .axis_desc_style((FAMILY, 14))
            .light_line_style(WHITE)
            .bold_line_style(RGBColor(225, 225, 225))
            .x_label_formatter(&x_format)
            .y_label_formatter(&y_format);
        if let Some(n) = n_categories {
            mesh.x_labels(2 * n + 1);
        } else if x1 - x0 <= 30.0
            && panel
                .series
                .iter()
                .flat_map(finite_points)
                .all(|p| p.0.fract() == 0.0)
        {
            // Whole numbers (rounds): a tick on each, none between.
            mesh.x_labels((x1 - x0) as usize + 1);
        }
        if last {
            mesh.x_desc(x_label);
        }
        mesh.draw().map_err(draw_error)?;

        // Bands under the lines, then the lines, then the levels.
        draw_bands(&mut chart, panel)?;
        draw_lines(&mut chart, panel)?;
        draw_levels(&mut chart, panel, (x0, x1))?;
        let named = panel.series.iter().any(|s| !s.name.is_empty()) || !panel.levels.is_empty();
        if named {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::LowerRight)
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(200, 200, 200))
                .label_font((FAMILY, 13))
                .draw()
                .map_err(draw_error)?;
        }
        Ok(())
    }
}

/// A legend entry's sample of a line: 20 pixels, solid or in two dashes.
fn legend_line(
    (x, y): (i32, i32),
    style: ShapeStyle,
    dashed: bool,
) -> plotters::element::DashedPathElement<std::vec::IntoIter<(i32, i32)>, i32> {
    let (dash, gap) = if dashed { (7, 5) } else { (20, 0) };
    plotters::element::DashedPathElement::new(vec![(x, y), (x + 20, y)], dash, gap, style)
}

fn band(p: &(f64, f64, f64)) -> f64 {
    if p.2 > 0.0 { p.2 } else { 0.0 }
}

fn finite_points(s: &Series) -> impl Iterator<Item = &(f64, f64, f64)> {
    s.points
        .iter()
        .filter(|p| p.0.is_finite() && p.1.is_finite())
}

/// A series' runs of consecutive finite points (a non-finite point breaks the line).
fn runs(s: &Series) -> Vec<Vec<(f64, f64, f64)>> {
    let mut out = vec![Vec::new()];
    for p in &s.points {
        if p.0.is_finite() && p.1.is_finite() {
            let std = if p.2.is_finite() { p.2 } else { 0.0 };
            out.last_mut().unwrap().push((p.0, p.1, std));
        } else if !out.last().unwrap().is_empty() {
            out.push(Vec::new());
        }
    }
    out.retain(|r| !r.is_empty());
    out
}

fn min_max(xs: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    xs.filter(|x| x.is_finite()).fold(None, |acc, x| match acc {
        None => Some((x, x)),
        Some((lo, hi)) => Some((lo.min(x), hi.max(x))),
    })
}

/// The y range holding every point, band and level, with a 5% margin.
fn auto_range(panel: &Panel) -> (f64, f64) {
    let ys = panel
        .series
        .iter()
        .flat_map(finite_points)
        .flat_map(|p| [p.1 + band(p), p.1 - band(p)])
        .chain(panel.levels.iter().map(|l| l.1));
    match min_max(ys) {
        Some((lo, hi)) if hi > lo => {
            let pad = 0.05 * (hi - lo);
            (lo - pad, hi + pad)
        }
        Some((v, _)) => {
            let pad = if v == 0.0 { 1.0 } else { 0.1 * v.abs() };
            (v - pad, v + pad)
        }
        None => (0.0, 1.0),
    }
}

/// A tick label: short, with k and M for thousands and millions, and scientific notation
/// for small magnitudes.
pub fn number(x: f64) -> String {
    let a = x.abs();
    let trim = |s: String| {
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_owned()
        } else {
            s
        }
    };
    if a == 0.0 {
        "0".into()
    } else if a >= 1e6 {
        format!("{}M", trim(format!("{:.2}", x / 1e6)))
    } else if a >= 1e4 {
        format!("{}k", trim(format!("{:.1}", x / 1e3)))
    } else if a >= 100.0 {
        format!("{x:.0}")
    } else if a >= 1.0 {
        trim(format!("{x:.2}"))
    } else if a >= 1e-3 {
        trim(format!("{x:.4}"))
    } else {
        format!("{x:.1e}")
    }
}

fn encode_png(rgb: &[u8], w: u32, h: u32) -> Result<Vec<u8>, ChartError> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().map_err(draw_error)?;
        writer.write_image_data(rgb).map_err(draw_error)?;
    }
    Ok(out)
}

/// Decodes a PNG into `(width, height, RGB or RGBA pixels, channels)`: for tests and for
/// callers that check a picture.
pub fn decode_png(bytes: &[u8]) -> Result<(u32, u32, Vec<u8>, usize), String> {
    let decoder = png::Decoder::new(bytes);
    let mut reader = decoder.read_info().map_err(|e| e.to_string())?;
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).map_err(|e| e.to_string())?;
    buf.truncate(info.buffer_size());
    Ok((info.width, info.height, buf, info.color_type.samples()))
}

/// A panel's chart: f64 along both axes.
type PanelChart<'a, DB> = ChartContext<
    'a,
    DB,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

/// Each series' band (its ± spread), filled under the lines.
fn draw_bands<DB: DrawingBackend>(
    chart: &mut PanelChart<'_, DB>,
    panel: &Panel,
) -> Result<(), ChartError> {
    for s in &panel.series {
        let (r, g, b) = colour(s.colour);
        for run in runs(s) {
            if run.iter().all(|p| band(p) == 0.0) {
                continue;
            }
            let mut outline: Vec<(f64, f64)> = run.iter().map(|p| (p.0, p.1 + band(p))).collect();
            outline.extend(run.iter().rev().map(|p| (p.0, p.1 - band(p))));
            chart
                .draw_series(std::iter::once(Polygon::new(
                    outline,
                    RGBColor(r, g, b).mix(0.18).filled(),
                )))
                .map_err(draw_error)?;
        }
    }
    Ok(())
}

/// Each series' line (dashed where asked), its markers, and its legend entry.
fn draw_lines<DB: DrawingBackend>(
    chart: &mut PanelChart<'_, DB>,
    panel: &Panel,
) -> Result<(), ChartError> {
    for s in &panel.series {
        let (r, g, b) = colour(s.colour);
        let style = RGBColor(r, g, b).stroke_width(2);
        let mut labelled = s.name.is_empty();
        for run in runs(s) {
            let pts: Vec<(f64, f64)> = run.iter().map(|p| (p.0, p.1)).collect();
            let anno = if s.dashed {
                chart
                    .draw_series(DashedLineSeries::new(pts.clone(), 8, 5, style))
                    .map_err(draw_error)?
            } else {
                chart
                    .draw_series(LineSeries::new(pts.clone(), style))
                    .map_err(draw_error)?
            };
            if !labelled {
                labelled = true;
                let dashed = s.dashed;
                anno.label(s.name.clone())
                    .legend(move |p| legend_line(p, RGBColor(r, g, b).stroke_width(2), dashed));
            }
            // A lone point would draw nothing as a line.
            if s.markers || pts.len() == 1 {
                chart
                    .draw_series(
                        pts.iter()
                            .map(|&p| Circle::new(p, 3, RGBColor(r, g, b).filled())),
                    )
                    .map_err(draw_error)?;
            }
        }
    }
    Ok(())
}

/// The panel's levels: dashed horizontal lines across `x0..x1`, named in the legend.
fn draw_levels<DB: DrawingBackend>(
    chart: &mut PanelChart<'_, DB>,
    panel: &Panel,
    (x0, x1): (f64, f64),
) -> Result<(), ChartError> {
    for (k, (name, value)) in panel.levels.iter().enumerate() {
        if !value.is_finite() {
            continue;
        }
        let c = RGBColor(60, 60, 60).mix(if k == 0 { 0.9 } else { 0.55 });
        chart
            .draw_series(DashedLineSeries::new(
                vec![(x0, *value), (x1, *value)],
                6,
                4,
                c.stroke_width(1),
            ))
            .map_err(draw_error)?
            .label(format!("{name} ({})", number(*value)))
            .legend(move |p| legend_line(p, c.stroke_width(1), true));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Chart {
        let mut c = Chart::new("a test", "rows", (640, 480));
        c.panels.push(Panel {
            y_label: "success".into(),
            series: vec![Series {
                name: "dagger".into(),
                points: (0..10)
                    .map(|i| (i as f64 * 100.0, (i as f64 / 10.0), 0.05))
                    .collect(),
                colour: 1,
                dashed: false,
                markers: true,
            }],
            levels: vec![("expert".into(), 0.95)],
            y_range: Some((0.0, 1.0)),
            x_axis: None,
        });
        c.panels.push(Panel {
            y_label: "loss".into(),
            series: vec![Series::line(
                "train",
                2,
                vec![(0.0, 1.0), (500.0, f64::NAN), (900.0, 0.1)],
            )],
            ..Panel::default()
        });
        c
    }

    #[test]
    fn a_png_has_the_size_asked_for_and_the_series_colours() {
        let png = sample().png().unwrap();
        let (w, h, px, ch) = decode_png(&png).unwrap();
        assert_eq!((w, h), (640, 480));
        let count = |(r, g, b): (u8, u8, u8)| {
            px.chunks(ch)
                .filter(|p| p[0] == r && p[1] == g && p[2] == b)
                .count()
        };
        assert!(count(colour(1)) > 50, "too few pixels of the first series");
        assert!(count(colour(2)) > 20, "too few pixels of the second series");
    }

    #[test]
    fn an_svg_keeps_its_text() {
        let svg = sample().svg().unwrap();
        assert!(svg.starts_with("<svg") && svg.contains("dagger") && svg.contains("expert"));
    }

    #[test]
    fn empty_and_odd_charts_are_refused() {
        let mut c = sample();
        c.panels[1].series[0].points = vec![(f64::NAN, 1.0, 0.0)];
        assert!(
            c.png().is_ok(),
            "a panel without a finite point draws its axes"
        );
        c.panels.clear();
        assert!(matches!(c.png(), Err(ChartError::Empty(_))));
        let mut c = sample();
        c.size = (10, 10);
        assert!(matches!(c.svg(), Err(ChartError::Size(10, 10))));
        assert!(matches!(
            sample().write(Path::new("/tmp/x.jpg")),
            Err(ChartError::Format(_))
        ));
    }

    #[test]
    fn numbers_are_short() {
        assert_eq!(number(0.0), "0");
        assert_eq!(number(12500.0), "12.5k");
        assert_eq!(number(2_000_000.0), "2M");
        assert_eq!(number(0.25), "0.25");
        assert_eq!(number(3e-4), "3.0e-4");
        assert_eq!(number(150.0), "150");
    }

    #[test]
    fn a_categorical_axis_draws() {
        let mut c = sample();
        c.panels.truncate(1);
        c.panels[0].x_axis = Some(("train.lr".into(), vec!["3e-4".into(), "1e-3".into()]));
        c.panels[0].series[0].points = vec![(0.0, 0.5, 0.1), (1.0, 0.7, 0.0)];
        assert!(c.svg().unwrap().contains("1e-3"));
    }
}
