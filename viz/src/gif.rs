//! Episodes as animated GIFs: each frame an env's [`Scene`] rasterised with tiny-skia
//! (anti-aliased), the effector's trail since the episode began, and a caption set in the
//! shipped font, encoded by the `gif` crate.
//!
//! A frame is drawn for the reset state and for the state after every step (every
//! `frame_skip`-th of those, and always an episode's last); each is shown for as long as
//! the simulated time it covers, and an episode's last frame a little longer.

use std::path::{Path, PathBuf};

use ab_glyph::{Font as _, PxScale, ScaleFont as _};
use imitate_envs::scene::{Colour, Scene, Shape, palette};
use tiny_skia::{FillRule, LineCap, Paint, PathBuilder, Pixmap, Rect, Stroke, Transform};

/// How a GIF is drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GifOptions {
    /// Width in pixels; the height follows the scene's aspect.
    pub width: u32,
    /// Draw every k-th state of an episode (and its last).
    pub frame_skip: u32,
    /// Simulated seconds per env step (`EnvSpec::step_dt`), for the frames' delays.
    pub step_dt: f32,
}

impl Default for GifOptions {
    fn default() -> Self {
        Self {
            width: 400,
            frame_skip: 1,
            step_dt: 0.02,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum GifError {
    #[error("cannot encode the GIF: {0}")]
    Encode(#[from] ::gif::EncodingError),
    #[error("cannot write {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("the GIF has no frame (no episode was recorded)")]
    Empty,
    #[error("a scene's view {0:?} is empty or not finite")]
    View([f32; 4]),
    #[error("a GIF {0} pixels wide is too narrow or too wide (64 to 2048)")]
    Width(u32),
    #[error("frame_skip must be at least 1")]
    FrameSkip,
}

/// Records frames into a GIF in memory; [`GifRecorder::write`] stores it.
pub struct GifRecorder {
    options: GifOptions,
    canvas: Option<Canvas>,
    trail: Vec<[f32; 2]>,
    /// States seen in the current episode (0 = its reset state).
    state: u32,
    frames: u32,
}

struct Canvas {
    encoder: ::gif::Encoder<Vec<u8>>,
    painter: Painter,
    rgba: Vec<u8>,
}

/// One picture of a scene as a GIF frame draws it (bodies, joints, goal, walls, the
/// effector's trail and a caption), for callers that want the pixels themselves: the
/// Python package's `render_mode="rgb_array"`.
pub struct Painter {
    pixmap: Pixmap,
    font: ab_glyph::FontRef<'static>,
}

impl GifRecorder {
    pub fn new(options: GifOptions) -> Result<Self, GifError> {
        if !(64..=2048).contains(&options.width) {
            return Err(GifError::Width(options.width));
        }
        if options.frame_skip == 0 {
            return Err(GifError::FrameSkip);
        }
        Ok(Self {
            options,
            canvas: None,
            trail: Vec::new(),
            state: 0,
            frames: 0,
        })
    }

    /// Frames drawn so far.
    pub fn frames(&self) -> u32 {
        self.frames
    }

    /// The next frame is an episode's reset state: its trail starts afresh.
    pub fn start_episode(&mut self) {
        self.trail.clear();
        self.state = 0;
    }

    /// One state of the current episode: drawn if it is the `frame_skip`-th since the
    /// last drawn or `last` (the episode's final state). `caption` is written top left,
    /// one line each. Returns whether a frame was drawn.
    pub fn state(
        &mut self,
        scene: &Scene,
        caption: &[String],
        last: bool,
    ) -> Result<bool, GifError> {
        let [x0, y0, x1, y1] = scene.view;
        if !(x1 > x0 && y1 > y0 && scene.view.iter().all(|v| v.is_finite())) {
            return Err(GifError::View(scene.view));
        }
        if let Some(p) = scene.effector {
            self.trail.push(p);
        }
        let t = self.state;
        self.state += 1;
        if !t.is_multiple_of(self.options.frame_skip) && !last {
            return Ok(false);
        }
        let skip = self.options.frame_skip;
        let canvas = match &mut self.canvas {
            Some(c) => c,
            None => self
                .canvas
                .insert(Canvas::new(self.options.width, scene.aspect())?),
        };
        canvas.paint(scene, &self.trail);
        canvas.caption(caption);
        // A frame stands for the `skip` steps after it; GIF delays are centiseconds and
        // most viewers treat below 2 as 10.
        let seconds = self.options.step_dt * skip as f32;
        let mut delay = (seconds * 100.0).round().max(2.0) as u16;
        if last {
            delay = delay.max(80);
        }
        canvas.emit(delay)?;
        self.frames += 1;
        Ok(true)
    }

    /// The GIF's bytes.
    pub fn finish(self) -> Result<Vec<u8>, GifError> {
        match self.canvas {
            Some(c) if self.frames > 0 => {
                Ok(c.encoder.into_inner().map_err(::gif::EncodingError::from)?)
            }
            _ => Err(GifError::Empty),
        }
    }

    /// Writes the GIF to `path` (through a temporary file and a rename); returns its frame
    /// count.
    pub fn write(self, path: &Path) -> Result<u32, GifError> {
        let frames = self.frames;
        let bytes = self.finish()?;
        imitate_durable::write_atomically(path, &bytes).map_err(|source| GifError::Io {
            path: path.to_owned(),
            source,
        })?;
        Ok(frames)
    }
}

fn paint_of(c: Colour) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color_rgba8(c.0, c.1, c.2, c.3);
    p.anti_alias = true;
    p
}

impl Canvas {
    fn new(width: u32, aspect: f32) -> Result<Self, GifError> {
        let painter = Painter::new(width, aspect)?;
        let (w, h) = (painter.width(), painter.height());
        let mut encoder = ::gif::Encoder::new(Vec::new(), w as u16, h as u16, &[])?;
        encoder.set_repeat(::gif::Repeat::Infinite)?;
        Ok(Self {
            encoder,
            rgba: vec![0; (w * h * 4) as usize],
            painter,
        })
    }

    fn paint(&mut self, scene: &Scene, trail: &[[f32; 2]]) {
        self.painter.paint(scene, trail);
    }

    fn caption(&mut self, lines: &[String]) {
        self.painter.caption(lines);
    }

    fn emit(&mut self, delay: u16) -> Result<(), GifError> {
        // Every pixel is opaque (the background is), so premultiplied RGBA is plain RGBA.
        let pixmap = &self.painter.pixmap;
        self.rgba.copy_from_slice(pixmap.data());
        let (w, h) = (pixmap.width() as u16, pixmap.height() as u16);
        let mut frame = ::gif::Frame::from_rgba_speed(w, h, &mut self.rgba, 10);
        frame.delay = delay;
        self.encoder.write_frame(&frame)?;
        Ok(())
    }
}

impl Painter {
    /// A picture `width` pixels wide (64 to 2048) and `width / aspect` high (even, at
    /// least 64); a scene's [`Scene::aspect`] gives its own shape.
    pub fn new(width: u32, aspect: f32) -> Result<Self, GifError> {
        if !(64..=2048).contains(&width) {
            return Err(GifError::Width(width));
        }
        let height = ((width as f32 / aspect).round() as u32).clamp(64, 2048) & !1;
        let pixmap = Pixmap::new(width, height).ok_or(GifError::Width(width))?;
        Ok(Self {
            pixmap,
            font: crate::font::face(),
        })
    }

    pub fn width(&self) -> u32 {
        self.pixmap.width()
    }

    pub fn height(&self) -> u32 {
        self.pixmap.height()
    }

    /// Draws `scene` with the effector's `trail` (oldest first) and the `caption` lines
    /// (none: no caption box) over whatever was drawn before.
    pub fn draw(
        &mut self,
        scene: &Scene,
        trail: &[[f32; 2]],
        caption: &[String],
    ) -> Result<(), GifError> {
        let [x0, y0, x1, y1] = scene.view;
        if !(x1 > x0 && y1 > y0 && scene.view.iter().all(|v| v.is_finite())) {
            return Err(GifError::View(scene.view));
        }
        self.paint(scene, trail);
        self.caption(caption);
        Ok(())
    }

    /// The picture as RGB bytes, row by row from the top: `out` must hold
    /// `width * height * 3`.
    pub fn rgb_into(&self, out: &mut [u8]) {
        // Every pixel is opaque (the background is), so premultiplied RGBA is plain RGBA.
        for (o, p) in out
            .chunks_exact_mut(3)
            .zip(self.pixmap.data().chunks_exact(4))
        {
            o.copy_from_slice(&p[..3]);
        }
    }

    /// World (metres, y up) to pixels: the view fills the picture, centred, aspect kept.
    fn transform(&self, view: [f32; 4]) -> (Transform, f32) {
        let [x0, y0, x1, y1] = view;
        let (w, h) = (self.pixmap.width() as f32, self.pixmap.height() as f32);
        let s = (w / (x1 - x0)).min(h / (y1 - y0));
        let ox = (w - s * (x1 - x0)) / 2.0;
        let oy = (h - s * (y1 - y0)) / 2.0;
        (
            Transform::from_row(s, 0.0, 0.0, -s, ox - x0 * s, h - oy + y0 * s),
            s,
        )
    }

    fn paint(&mut self, scene: &Scene, trail: &[[f32; 2]]) {
        let bg = palette::BACKGROUND;
        self.pixmap
            .fill(tiny_skia::Color::from_rgba8(bg.0, bg.1, bg.2, 255));
        let (ts, scale) = self.transform(scene.view);
        if trail.len() >= 2 {
            let mut pb = PathBuilder::new();
            pb.move_to(trail[0][0], trail[0][1]);
            for p in &trail[1..] {
                pb.line_to(p[0], p[1]);
            }
            if let Some(path) = pb.finish() {
                let stroke = Stroke {
                    width: 2.0 / scale,
                    line_cap: LineCap::Round,
                    ..Stroke::default()
                };
                let paint = paint_of(palette::EFFECTOR.with_alpha(150));
                self.pixmap.stroke_path(&path, &paint, &stroke, ts, None);
            }
        }
        for shape in &scene.shapes {
            draw_shape(&mut self.pixmap, shape, ts);
        }
    }

    /// Writes `lines` top left, dark on a light box, straight onto the (opaque) pixels.
    fn caption(&mut self, lines: &[String]) {
        if lines.is_empty() {
            return;
        }
        let px = (self.pixmap.width() as f32 / 30.0).clamp(11.0, 22.0);
        let scale = PxScale::from(px);
        let scaled = self.font.as_scaled(scale);
        let line_h = scaled.height() + scaled.line_gap();
        let widest = lines
            .iter()
            .map(|l| {
                l.chars()
                    .map(|c| scaled.h_advance(self.font.glyph_id(c)))
                    .sum::<f32>()
            })
            .fold(0.0, f32::max);
        let pad = px * 0.4;
        if let Some(r) = Rect::from_xywh(
            0.0,
            0.0,
            widest + 2.0 * pad,
            line_h * lines.len() as f32 + pad,
        ) {
            let paint = paint_of(Colour(255, 255, 255, 200));
            self.pixmap
                .fill_rect(r, &paint, Transform::identity(), None);
        }
        let (w, h) = (self.pixmap.width() as i32, self.pixmap.height() as i32);
        let data = self.pixmap.data_mut();
        for (k, line) in lines.iter().enumerate() {
            let mut x = pad;
            let baseline = pad * 0.5 + scaled.ascent() + k as f32 * line_h;
            for c in line.chars() {
                let id = self.font.glyph_id(c);
                let glyph = id.with_scale_and_position(scale, ab_glyph::point(x, baseline));
                x += scaled.h_advance(id);
                let Some(outlined) = self.font.outline_glyph(glyph) else {
                    continue;
                };
                let bounds = outlined.px_bounds();
                outlined.draw(|gx, gy, coverage| {
                    let (px, py) = (
                        bounds.min.x as i32 + gx as i32,
                        bounds.min.y as i32 + gy as i32,
                    );
                    if px < 0 || py < 0 || px >= w || py >= h {
                        return;
                    }
                    let i = ((py * w + px) * 4) as usize;
                    let a = coverage.clamp(0.0, 1.0);
                    for (ch, ink) in data[i..i + 3].iter_mut().zip([30.0f32, 30.0, 36.0]) {
                        *ch = (*ch as f32 * (1.0 - a) + ink * a).round() as u8;
                    }
                });
            }
        }
    }
}

/// Draws one shape of a scene onto `pixmap` through the view transform `ts`.
fn draw_shape(pixmap: &mut Pixmap, shape: &Shape, ts: Transform) {
    match *shape {
        Shape::Circle {
            centre,
            radius,
            fill,
            outline,
            outline_width,
        } => {
            if let Some(path) = PathBuilder::from_circle(centre[0], centre[1], radius) {
                pixmap.fill_path(&path, &paint_of(fill), FillRule::Winding, ts, None);
                if outline_width > 0.0 {
                    let stroke = Stroke {
                        width: outline_width,
                        ..Stroke::default()
                    };
                    pixmap.stroke_path(&path, &paint_of(outline), &stroke, ts, None);
                }
            }
        }
        Shape::Segment {
            a,
            b,
            width,
            colour,
        } => {
            let mut pb = PathBuilder::new();
            pb.move_to(a[0], a[1]);
            pb.line_to(b[0], b[1]);
            if let Some(path) = pb.finish() {
                let stroke = Stroke {
                    width,
                    line_cap: LineCap::Round,
                    ..Stroke::default()
                };
                pixmap.stroke_path(&path, &paint_of(colour), &stroke, ts, None);
            }
        }
        Shape::Rect { min, max, fill } => {
            if let Some(r) = Rect::from_ltrb(min[0], min[1], max[0], max[1]) {
                pixmap.fill_rect(r, &paint_of(fill), ts, None);
            }
        }
        Shape::Ring {
            centre,
            radius,
            width,
            colour,
        } => {
            if let Some(path) = PathBuilder::from_circle(centre[0], centre[1], radius) {
                let stroke = Stroke {
                    width,
                    ..Stroke::default()
                };
                pixmap.stroke_path(&path, &paint_of(colour), &stroke, ts, None);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene(x: f32) -> Scene {
        let mut s = Scene::new([-1.0, -1.0, 1.0, 1.0]);
        s.push(Shape::Rect {
            min: [-1.0, -1.0],
            max: [1.0, -0.8],
            fill: palette::WALL,
        })
        .push(Shape::Circle {
            centre: [x, 0.0],
            radius: 0.2,
            fill: palette::BODY,
            outline: palette::JOINT,
            outline_width: 0.02,
        });
        s.effector = Some([x, 0.0]);
        s
    }

    fn frames_of(bytes: &[u8]) -> Vec<(u16, u16, u16)> {
        let mut opts = ::gif::DecodeOptions::new();
        opts.set_color_output(::gif::ColorOutput::RGBA);
        let mut d = opts.read_info(bytes).unwrap();
        let mut out = Vec::new();
        while let Some(f) = d.read_next_frame().unwrap() {
            out.push((f.width, f.height, f.delay));
        }
        out
    }

    #[test]
    fn one_frame_per_state_or_per_skip_and_the_last_always() {
        for (skip, expected) in [(1u32, 2 * 11), (3, 2 * 5)] {
            let mut g = GifRecorder::new(GifOptions {
                width: 128,
                frame_skip: skip,
                step_dt: 0.05,
            })
            .unwrap();
            for _ in 0..2 {
                g.start_episode();
                for t in 0..=10 {
                    g.state(&scene(t as f32 / 20.0), &[format!("step {t}")], t == 10)
                        .unwrap();
                }
            }
            assert_eq!(g.frames(), expected);
            let frames = frames_of(&g.finish().unwrap());
            assert_eq!(frames.len(), expected as usize, "skip {skip}");
            assert!(frames.iter().all(|f| (f.0, f.1) == (128, 128)));
            assert_eq!(frames[0].2, (5 * skip) as u16);
            assert_eq!(
                frames.last().unwrap().2,
                80,
                "the episode's last frame lingers"
            );
        }
    }

    #[test]
    fn a_frame_shows_the_bodies_and_the_caption() {
        let mut c = Canvas::new(200, 1.0).unwrap();
        c.paint(&scene(0.0), &[]);
        let body = palette::BODY;
        let at = |c: &Canvas, x: u32, y: u32| {
            let p = c.painter.pixmap.pixel(x, y).unwrap();
            (p.red(), p.green(), p.blue())
        };
        assert_eq!(
            at(&c, 100, 100),
            (body.0, body.1, body.2),
            "the disk's centre"
        );
        let wall = palette::WALL;
        assert_eq!(
            at(&c, 100, 195),
            (wall.0, wall.1, wall.2),
            "the floor, y up"
        );
        let before = c.painter.pixmap.data().to_vec();
        c.caption(&["step 3".into()]);
        assert_ne!(before, c.painter.pixmap.data(), "the caption drew nothing");
    }

    #[test]
    fn bad_input_is_refused() {
        assert!(matches!(
            GifRecorder::new(GifOptions {
                width: 10,
                ..GifOptions::default()
            }),
            Err(GifError::Width(10))
        ));
        let mut g = GifRecorder::new(GifOptions::default()).unwrap();
        let mut s = scene(0.0);
        s.view = [0.0, 0.0, 0.0, 1.0];
        assert!(matches!(g.state(&s, &[], false), Err(GifError::View(_))));
        assert!(matches!(g.finish(), Err(GifError::Empty)));
    }
}
