//! A small RGB raster with a transform from drawing to pixel coordinates: thick polylines,
//! filled rotated boxes, rings and rectangles, blended with an opacity, and text in an 8x8
//! bitmap font.

pub type Color = [u8; 3];

pub struct Canvas {
    width: u32,
    height: u32,
    rgb: Vec<u8>,
    /// Pixel = origin + drawing coordinate * scale, per axis.
    origin: (f64, f64),
    scale: (f64, f64),
}

impl Canvas {
    /// A square picture of the world: `side` metres around (cx, cy), y up.
    pub fn new(size: u32, background: Color, cx: f64, cy: f64, side: f64) -> Self {
        let s = f64::from(size) / side;
        let half = f64::from(size) / 2.0;
        Canvas { origin: (half - cx * s, half + cy * s), scale: (s, -s), ..Self::in_pixels(size, size, background) }
    }

    /// A picture drawn in pixel coordinates, y down.
    pub fn in_pixels(width: u32, height: u32, background: Color) -> Self {
        let rgb = background.iter().copied().cycle().take((width * height * 3) as usize).collect();
        Canvas { width, height, rgb, origin: (0.0, 0.0), scale: (1.0, 1.0) }
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    pub fn pixels(&self) -> &[u8] {
        &self.rgb
    }

    fn to_pixel(&self, p: [f64; 2]) -> (f64, f64) {
        (self.origin.0 + p[0] * self.scale.0, self.origin.1 + p[1] * self.scale.1)
    }

    fn blend(&mut self, x: i64, y: i64, color: Color, alpha: f64) {
        if x < 0 || y < 0 || x >= i64::from(self.width) || y >= i64::from(self.height) {
            return;
        }
        let i = ((y as u32 * self.width + x as u32) * 3) as usize;
        for (channel, &target) in self.rgb[i..i + 3].iter_mut().zip(&color) {
            let old = f64::from(*channel);
            *channel = (old + (f64::from(target) - old) * alpha).round() as u8;
        }
    }

    /// A disc of `radius` pixels.
    fn dot(&mut self, (px, py): (f64, f64), radius: f64, color: Color, alpha: f64) {
        let r = radius.max(0.5);
        for y in (py - r).floor() as i64..=(py + r).ceil() as i64 {
            for x in (px - r).floor() as i64..=(px + r).ceil() as i64 {
                if (x as f64 - px).powi(2) + (y as f64 - py).powi(2) <= r * r {
                    self.blend(x, y, color, alpha);
                }
            }
        }
    }

    /// A line `width` drawing units wide (at least a pixel) through `points`.
    pub fn polyline(&mut self, points: &[[f64; 2]], width: f64, color: Color, alpha: f64) {
        let radius = (width * self.scale.0.abs() / 2.0).max(0.6);
        let mut painted = std::collections::HashSet::new();
        for pair in points.windows(2) {
            let (a, b) = (self.to_pixel(pair[0]), self.to_pixel(pair[1]));
            let steps = ((b.0 - a.0).hypot(b.1 - a.1) / (radius * 0.5).max(0.5)).ceil().max(1.0) as usize;
            for s in 0..=steps {
                let t = s as f64 / steps as f64;
                let p = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
                // Paint each pixel once per line, so overlapping discs do not darken it.
                let r = radius;
                for y in (p.1 - r).floor() as i64..=(p.1 + r).ceil() as i64 {
                    for x in (p.0 - r).floor() as i64..=(p.0 + r).ceil() as i64 {
                        if (x as f64 - p.0).powi(2) + (y as f64 - p.1).powi(2) <= r * r && painted.insert((x, y)) {
                            self.blend(x, y, color, alpha);
                        }
                    }
                }
            }
        }
    }

    /// A filled box centred at `centre`, turned by `heading`, `length` x `width` metres.
    pub fn rotated_box(&mut self, centre: [f64; 2], heading: f64, length: f64, width: f64, color: Color, alpha: f64) {
        let (c, s) = (heading.cos(), heading.sin());
        let corners: Vec<(f64, f64)> = [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)]
            .iter()
            .map(|(u, v)| {
                let (dx, dy) = (u * length / 2.0, v * width / 2.0);
                self.to_pixel([centre[0] + dx * c - dy * s, centre[1] + dx * s + dy * c])
            })
            .collect();
        let (min_y, max_y) =
            corners.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.1), b.max(p.1)));
        let (min_x, max_x) =
            corners.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.0), b.max(p.0)));
        let inside = |x: f64, y: f64| {
            (0..4).all(|i| {
                let (a, b) = (corners[i], corners[(i + 1) % 4]);
                (b.0 - a.0) * (y - a.1) - (b.1 - a.1) * (x - a.0) <= 0.0
            }) || (0..4).all(|i| {
                let (a, b) = (corners[i], corners[(i + 1) % 4]);
                (b.0 - a.0) * (y - a.1) - (b.1 - a.1) * (x - a.0) >= 0.0
            })
        };
        for y in min_y.floor() as i64..=max_y.ceil() as i64 {
            for x in min_x.floor() as i64..=max_x.ceil() as i64 {
                if inside(x as f64 + 0.5, y as f64 + 0.5) {
                    self.blend(x, y, color, alpha);
                }
            }
        }
        for i in 0..4 {
            let (a, b) = (corners[i], corners[(i + 1) % 4]);
            for t in 0..=16 {
                let t = f64::from(t) / 16.0;
                self.dot((a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1)), 0.8, [30, 30, 30], alpha);
            }
        }
    }

    /// A circle of `radius` metres drawn `width` metres wide.
    pub fn ring(&mut self, centre: [f64; 2], radius: f64, width: f64, color: Color, alpha: f64) {
        let points: Vec<[f64; 2]> = (0..=48)
            .map(|i| {
                let a = f64::from(i) / 48.0 * std::f64::consts::TAU;
                [centre[0] + radius * a.cos(), centre[1] + radius * a.sin()]
            })
            .collect();
        self.polyline(&points, width, color, alpha);
    }

    /// The pixels from (x0, y0) up to, not including, (x1, y1), in pixel coordinates.
    pub fn fill_rect(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), color: Color) {
        for y in y0..y1 {
            for x in x0..x1 {
                self.blend(x, y, color, 1.0);
            }
        }
    }

    /// `text` with its top left corner at (x, y) in pixel coordinates, each font pixel drawn as
    /// `zoom` x `zoom`; characters outside ASCII are drawn as `?`.
    pub fn text(&mut self, (x, y): (i64, i64), text: &str, color: Color, zoom: i64) {
        for (i, c) in text.chars().enumerate() {
            let glyph = font8x8::legacy::BASIC_LEGACY[if c.is_ascii() { c as usize } else { '?' as usize }];
            let left = x + i as i64 * GLYPH * zoom;
            for (row, bits) in glyph.iter().enumerate() {
                for column in 0..GLYPH {
                    if bits >> column & 1 == 1 {
                        let (px, py) = (left + column * zoom, y + row as i64 * zoom);
                        self.fill_rect((px, py), (px + zoom, py + zoom), color);
                    }
                }
            }
        }
    }
}

/// Pixels per side of a glyph of the font.
pub const GLYPH: i64 = 8;
