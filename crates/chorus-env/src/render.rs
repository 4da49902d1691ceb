//! A small software rasteriser: every environment draws its state into a [`Frame`] of RGB
//! pixels, which the CLI encodes as PNG or GIF. Kept dependency-free so environments stay light.

/// An RGB colour.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Rgb(pub u8, pub u8, pub u8);

impl Rgb {
    /// White.
    pub const WHITE: Rgb = Rgb(255, 255, 255);
    /// Black.
    pub const BLACK: Rgb = Rgb(0, 0, 0);
    /// Mid grey.
    pub const GREY: Rgb = Rgb(128, 128, 128);
    /// Light grey, used for grid lines.
    pub const LIGHT_GREY: Rgb = Rgb(210, 210, 210);

    /// From float channels in `[0, 1]` (the MPE colour convention).
    pub fn from_f32(r: f32, g: f32, b: f32) -> Rgb {
        let c = |x: f32| (x.clamp(0.0, 1.0) * 255.0).round() as u8;
        Rgb(c(r), c(g), c(b))
    }

    /// Linear blend: `self` at `1 - t`, `other` at `t`.
    pub fn mix(self, other: Rgb, t: f32) -> Rgb {
        let t = t.clamp(0.0, 1.0);
        let m = |a: u8, b: u8| (a as f32 * (1.0 - t) + b as f32 * t).round() as u8;
        Rgb(m(self.0, other.0), m(self.1, other.1), m(self.2, other.2))
    }
}

/// An RGB image, row-major, 3 bytes per pixel, origin at the top-left.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width * height * 3` bytes.
    pub rgb: Vec<u8>,
}

/// A [`Frame`] is also the drawing surface.
pub type Canvas = Frame;

impl Frame {
    /// A frame filled with `bg`.
    pub fn new(width: u32, height: u32, bg: Rgb) -> Self {
        let mut rgb = Vec::with_capacity((width * height * 3) as usize);
        for _ in 0..width * height {
            rgb.extend_from_slice(&[bg.0, bg.1, bg.2]);
        }
        Self { width, height, rgb }
    }

    /// The colour at `(x, y)`, or `None` outside the frame.
    pub fn pixel(&self, x: u32, y: u32) -> Option<Rgb> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = ((y * self.width + x) * 3) as usize;
        Some(Rgb(self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]))
    }

    /// Blends `c` into pixel `(x, y)` with opacity `alpha`; ignores pixels outside the frame.
    #[inline]
    pub fn blend(&mut self, x: i64, y: i64, c: Rgb, alpha: f32) {
        if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 || alpha <= 0.0 {
            return;
        }
        let i = ((y as u32 * self.width + x as u32) * 3) as usize;
        let old = Rgb(self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]);
        let new = old.mix(c, alpha);
        self.rgb[i] = new.0;
        self.rgb[i + 1] = new.1;
        self.rgb[i + 2] = new.2;
    }

    /// Fills the axis-aligned rectangle with corner `(x, y)` and size `w × h` (pixels), clipped.
    pub fn fill_rect(&mut self, x: i64, y: i64, w: i64, h: i64, c: Rgb) {
        self.blend_rect(x, y, w, h, c, 1.0);
    }

    /// Like [`Frame::fill_rect`] with opacity `alpha` (view windows, heat-map overlays).
    pub fn blend_rect(&mut self, x: i64, y: i64, w: i64, h: i64, c: Rgb, alpha: f32) {
        for yy in y.max(0)..(y + h).min(self.height as i64) {
            for xx in x.max(0)..(x + w).min(self.width as i64) {
                self.blend(xx, yy, c, alpha);
            }
        }
    }

    /// Outline of a rectangle, `t` pixels thick, drawn inside its bounds.
    pub fn stroke_rect(&mut self, x: i64, y: i64, w: i64, h: i64, t: i64, c: Rgb) {
        self.fill_rect(x, y, w, t, c);
        self.fill_rect(x, y + h - t, w, t, c);
        self.fill_rect(x, y, t, h, c);
        self.fill_rect(x + w - t, y, t, h, c);
    }

    /// An anti-aliased disc centred at `(cx, cy)` with radius `r` (pixels, sub-pixel precise).
    pub fn fill_circle(&mut self, cx: f32, cy: f32, r: f32, c: Rgb) {
        self.ring(cx, cy, 0.0, r, c, 1.0);
    }

    /// A disc with opacity `alpha`.
    pub fn blend_circle(&mut self, cx: f32, cy: f32, r: f32, c: Rgb, alpha: f32) {
        self.ring(cx, cy, 0.0, r, c, alpha);
    }

    /// A circle outline `t` pixels thick, centred on radius `r`.
    pub fn stroke_circle(&mut self, cx: f32, cy: f32, r: f32, t: f32, c: Rgb) {
        self.ring(cx, cy, (r - t / 2.0).max(0.0), r + t / 2.0, c, 1.0);
    }

    fn ring(&mut self, cx: f32, cy: f32, r_in: f32, r_out: f32, c: Rgb, alpha: f32) {
        let x0 = (cx - r_out - 1.0).floor() as i64;
        let x1 = (cx + r_out + 1.0).ceil() as i64;
        let y0 = (cy - r_out - 1.0).floor() as i64;
        let y1 = (cy + r_out + 1.0).ceil() as i64;
        for y in y0..=y1 {
            for x in x0..=x1 {
                let d = ((x as f32 + 0.5 - cx).powi(2) + (y as f32 + 0.5 - cy).powi(2)).sqrt();
                // Coverage of a one-pixel-wide edge on both borders.
                let outer = (r_out - d + 0.5).clamp(0.0, 1.0);
                let inner = if r_in > 0.0 {
                    (d - r_in + 0.5).clamp(0.0, 1.0)
                } else {
                    1.0
                };
                self.blend(x, y, c, alpha * outer.min(inner));
            }
        }
    }

    /// A straight line `t` pixels thick between two points.
    pub fn line(&mut self, x0: f32, y0: f32, x1: f32, y1: f32, t: f32, c: Rgb) {
        let len = ((x1 - x0).powi(2) + (y1 - y0).powi(2)).sqrt().max(1e-6);
        let steps = (len * 2.0).ceil() as usize + 1;
        for k in 0..=steps {
            let s = k as f32 / steps as f32;
            self.fill_circle(x0 + s * (x1 - x0), y0 + s * (y1 - y0), t / 2.0, c);
        }
    }
}

/// Glyph rows of the built-in 5×7 bitmap font (bit 4 = leftmost pixel). Lower-case letters
/// are drawn as capitals; characters without a glyph are drawn as `?`.
fn glyph(ch: char) -> [u8; 7] {
    match ch.to_ascii_uppercase() {
        '0' => [
            0b01110, 0b10001, 0b10011, 0b10101, 0b11001, 0b10001, 0b01110,
        ],
        '1' => [
            0b00100, 0b01100, 0b00100, 0b00100, 0b00100, 0b00100, 0b01110,
        ],
        '2' => [
            0b01110, 0b10001, 0b00001, 0b00010, 0b00100, 0b01000, 0b11111,
        ],
        '3' => [
            0b11111, 0b00010, 0b00100, 0b00010, 0b00001, 0b10001, 0b01110,
        ],
        '4' => [
            0b00010, 0b00110, 0b01010, 0b10010, 0b11111, 0b00010, 0b00010,
        ],
        '5' => [
            0b11111, 0b10000, 0b11110, 0b00001, 0b00001, 0b10001, 0b01110,
        ],
        '6' => [
            0b00110, 0b01000, 0b10000, 0b11110, 0b10001, 0b10001, 0b01110,
        ],
        '7' => [
            0b11111, 0b00001, 0b00010, 0b00100, 0b01000, 0b01000, 0b01000,
        ],
        '8' => [
            0b01110, 0b10001, 0b10001, 0b01110, 0b10001, 0b10001, 0b01110,
        ],
        '9' => [
            0b01110, 0b10001, 0b10001, 0b01111, 0b00001, 0b00010, 0b01100,
        ],
        'A' => [
            0b01110, 0b10001, 0b10001, 0b11111, 0b10001, 0b10001, 0b10001,
        ],
        'B' => [
            0b11110, 0b10001, 0b10001, 0b11110, 0b10001, 0b10001, 0b11110,
        ],
        'C' => [
            0b01110, 0b10001, 0b10000, 0b10000, 0b10000, 0b10001, 0b01110,
        ],
        'D' => [
            0b11100, 0b10010, 0b10001, 0b10001, 0b10001, 0b10010, 0b11100,
        ],
        'E' => [
            0b11111, 0b10000, 0b10000, 0b11110, 0b10000, 0b10000, 0b11111,
        ],
        'F' => [
            0b11111, 0b10000, 0b10000, 0b11110, 0b10000, 0b10000, 0b10000,
        ],
        'G' => [
            0b01110, 0b10001, 0b10000, 0b10111, 0b10001, 0b10001, 0b01111,
        ],
        'H' => [
            0b10001, 0b10001, 0b10001, 0b11111, 0b10001, 0b10001, 0b10001,
        ],
        'I' => [
            0b01110, 0b00100, 0b00100, 0b00100, 0b00100, 0b00100, 0b01110,
        ],
        'J' => [
            0b00111, 0b00010, 0b00010, 0b00010, 0b00010, 0b10010, 0b01100,
        ],
        'K' => [
            0b10001, 0b10010, 0b10100, 0b11000, 0b10100, 0b10010, 0b10001,
        ],
        'L' => [
            0b10000, 0b10000, 0b10000, 0b10000, 0b10000, 0b10000, 0b11111,
        ],
        'M' => [
            0b10001, 0b11011, 0b10101, 0b10101, 0b10001, 0b10001, 0b10001,
        ],
        'N' => [
            0b10001, 0b10001, 0b11001, 0b10101, 0b10011, 0b10001, 0b10001,
        ],
        'O' => [
            0b01110, 0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b01110,
        ],
        'P' => [
            0b11110, 0b10001, 0b10001, 0b11110, 0b10000, 0b10000, 0b10000,
        ],
        'Q' => [
            0b01110, 0b10001, 0b10001, 0b10001, 0b10101, 0b10010, 0b01101,
        ],
        'R' => [
            0b11110, 0b10001, 0b10001, 0b11110, 0b10100, 0b10010, 0b10001,
        ],
        'S' => [
            0b01111, 0b10000, 0b10000, 0b01110, 0b00001, 0b00001, 0b11110,
        ],
        'T' => [
            0b11111, 0b00100, 0b00100, 0b00100, 0b00100, 0b00100, 0b00100,
        ],
        'U' => [
            0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b01110,
        ],
        'V' => [
            0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b01010, 0b00100,
        ],
        'W' => [
            0b10001, 0b10001, 0b10001, 0b10101, 0b10101, 0b10101, 0b01010,
        ],
        'X' => [
            0b10001, 0b10001, 0b01010, 0b00100, 0b01010, 0b10001, 0b10001,
        ],
        'Y' => [
            0b10001, 0b10001, 0b10001, 0b01010, 0b00100, 0b00100, 0b00100,
        ],
        'Z' => [
            0b11111, 0b00001, 0b00010, 0b00100, 0b01000, 0b10000, 0b11111,
        ],
        ' ' => [0; 7],
        '.' => [0, 0, 0, 0, 0, 0b01100, 0b01100],
        ',' => [0, 0, 0, 0, 0b01100, 0b00100, 0b01000],
        ':' => [0, 0b01100, 0b01100, 0, 0b01100, 0b01100, 0],
        ';' => [0, 0b01100, 0b01100, 0, 0b01100, 0b00100, 0b01000],
        '-' => [0, 0, 0, 0b11111, 0, 0, 0],
        '+' => [0, 0b00100, 0b00100, 0b11111, 0b00100, 0b00100, 0],
        '=' => [0, 0, 0b11111, 0, 0b11111, 0, 0],
        '/' => [
            0b00001, 0b00010, 0b00010, 0b00100, 0b01000, 0b01000, 0b10000,
        ],
        '(' => [
            0b00010, 0b00100, 0b01000, 0b01000, 0b01000, 0b00100, 0b00010,
        ],
        ')' => [
            0b01000, 0b00100, 0b00010, 0b00010, 0b00010, 0b00100, 0b01000,
        ],
        '[' => [
            0b01110, 0b01000, 0b01000, 0b01000, 0b01000, 0b01000, 0b01110,
        ],
        ']' => [
            0b01110, 0b00010, 0b00010, 0b00010, 0b00010, 0b00010, 0b01110,
        ],
        '%' => [
            0b11000, 0b11001, 0b00010, 0b00100, 0b01000, 0b10011, 0b00011,
        ],
        '!' => [0b00100, 0b00100, 0b00100, 0b00100, 0b00100, 0, 0b00100],
        '\'' => [0b00100, 0b00100, 0b01000, 0, 0, 0, 0],
        '"' => [0b01010, 0b01010, 0, 0, 0, 0, 0],
        '_' => [0, 0, 0, 0, 0, 0, 0b11111],
        '<' => [
            0b00010, 0b00100, 0b01000, 0b10000, 0b01000, 0b00100, 0b00010,
        ],
        '>' => [
            0b01000, 0b00100, 0b00010, 0b00001, 0b00010, 0b00100, 0b01000,
        ],
        '#' => [
            0b01010, 0b01010, 0b11111, 0b01010, 0b11111, 0b01010, 0b01010,
        ],
        '*' => [0, 0b00100, 0b10101, 0b01110, 0b10101, 0b00100, 0],
        _ => [0b01110, 0b10001, 0b00001, 0b00010, 0b00100, 0, 0b00100],
    }
}

/// Horizontal advance of one character of the built-in font at scale 1 (5 pixels + 1 gap).
pub const GLYPH_ADVANCE: u32 = 6;
/// Line height of the built-in font at scale 1 (7 pixels + 2 gap).
pub const LINE_HEIGHT: u32 = 9;

impl Frame {
    /// Writes `s` with the built-in 5×7 bitmap font, top-left corner at `(x, y)`, each font
    /// pixel drawn as a `scale × scale` square (clipped at the frame's border). `\n` starts a
    /// new line. Captions (step, reward, oracle sentences) need no font file or dependency.
    pub fn text(&mut self, x: i64, y: i64, s: &str, scale: u32, c: Rgb) {
        let k = scale.max(1) as i64;
        let (mut cx, mut cy) = (x, y);
        for ch in s.chars() {
            if ch == '\n' {
                cx = x;
                cy += LINE_HEIGHT as i64 * k;
                continue;
            }
            for (row, bits) in glyph(ch).iter().enumerate() {
                for col in 0..5 {
                    if bits & (0b10000 >> col) != 0 {
                        self.fill_rect(cx + col * k, cy + row as i64 * k, k, k, c);
                    }
                }
            }
            cx += GLYPH_ADVANCE as i64 * k;
        }
    }

    /// Size `(width, height)` in pixels that [`Frame::text`] covers for `s` at `scale`.
    pub fn text_size(s: &str, scale: u32) -> (u32, u32) {
        let k = scale.max(1);
        let lines = s.split('\n');
        let (mut w, mut n) = (0u32, 0u32);
        for l in lines {
            w = w.max(l.chars().count() as u32 * GLYPH_ADVANCE);
            n += 1;
        }
        (
            w.saturating_sub(1) * k,
            (n * LINE_HEIGHT).saturating_sub(2) * k,
        )
    }

    /// This frame with a white band of `lines` below it, each written with [`Frame::text`]
    /// (used for the step, reward and oracle sentences under rendered episodes).
    pub fn with_caption(&self, lines: &[String], scale: u32) -> Frame {
        if lines.is_empty() {
            return self.clone();
        }
        let k = scale.max(1);
        let band = lines.len() as u32 * LINE_HEIGHT * k + 4 * k;
        let mut f = Frame::new(self.width, self.height + band, Rgb::WHITE);
        f.rgb[..self.rgb.len()].copy_from_slice(&self.rgb);
        for (i, l) in lines.iter().enumerate() {
            let y = (self.height + 2 * k + i as u32 * LINE_HEIGHT * k) as i64;
            f.text(2 * k as i64, y, l, k, Rgb::BLACK);
        }
        f
    }
}

/// Maps a square world region (MPE's `[-extent, extent]²`, y up) onto a frame (y down).
#[derive(Clone, Copy, Debug)]
pub struct WorldView {
    /// Half-width of the visible world square.
    pub extent: f32,
    /// Frame side in pixels.
    pub size: u32,
}

impl WorldView {
    /// Pixel coordinates of world point `(x, y)`.
    pub fn to_px(&self, x: f32, y: f32) -> (f32, f32) {
        let s = self.size as f32 / (2.0 * self.extent);
        ((x + self.extent) * s, (self.extent - y) * s)
    }

    /// A world length in pixels.
    pub fn len_px(&self, l: f32) -> f32 {
        l * self.size as f32 / (2.0 * self.extent)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn circle_covers_centre_not_corner() {
        let mut f = Frame::new(20, 20, Rgb::WHITE);
        f.fill_circle(10.0, 10.0, 4.0, Rgb::BLACK);
        assert_eq!(f.pixel(10, 10), Some(Rgb::BLACK));
        assert_eq!(f.pixel(0, 0), Some(Rgb::WHITE));
        assert_eq!(f.pixel(20, 0), None);
    }

    #[test]
    fn text_draws_glyph_pixels() {
        let mut f = Frame::new(30, 10, Rgb::WHITE);
        f.text(0, 0, "1-", 1, Rgb::BLACK);
        // '1': column 2 of every row is set, column 0 of row 0 is not.
        for row in 0..7 {
            assert_eq!(f.pixel(2, row), Some(Rgb::BLACK), "row {row}");
        }
        assert_eq!(f.pixel(0, 0), Some(Rgb::WHITE));
        // '-' starts at x = 6: row 3 only.
        assert_eq!(f.pixel(6, 3), Some(Rgb::BLACK));
        assert_eq!(f.pixel(6, 2), Some(Rgb::WHITE));
        assert_eq!(Frame::text_size("1-", 1), (11, 7));
        assert_eq!(Frame::text_size("ab\nc", 2), (22, 32));
        // Scale 2 doubles every font pixel; clipping at the border does not panic.
        let mut g = Frame::new(4, 4, Rgb::WHITE);
        g.text(-3, -3, "W?\u{e9}", 2, Rgb::BLACK);
    }

    #[test]
    fn caption_band_is_added_below() {
        let f = Frame::new(50, 20, Rgb::BLACK);
        let g = f.with_caption(&["T=1".to_string(), "R=2".to_string()], 1);
        assert_eq!((g.width, g.height), (50, 20 + 2 * LINE_HEIGHT + 4));
        assert_eq!(g.pixel(10, 10), Some(Rgb::BLACK));
        assert_eq!(g.pixel(49, 20 + 2 * LINE_HEIGHT + 3), Some(Rgb::WHITE));
        assert_eq!(f.with_caption(&[], 1), f);
    }

    #[test]
    fn world_view_maps_corners() {
        let v = WorldView {
            extent: 1.0,
            size: 200,
        };
        assert_eq!(v.to_px(-1.0, 1.0), (0.0, 0.0));
        assert_eq!(v.to_px(1.0, -1.0), (200.0, 200.0));
        assert_eq!(v.len_px(0.5), 50.0);
    }
}
