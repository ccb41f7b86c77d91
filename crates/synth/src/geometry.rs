//! Planar paths with arc-length parametrisation: lanes, routes and walkways.

pub type Vec2 = [f64; 2];

pub fn add(a: Vec2, b: Vec2) -> Vec2 {
    [a[0] + b[0], a[1] + b[1]]
}

pub fn sub(a: Vec2, b: Vec2) -> Vec2 {
    [a[0] - b[0], a[1] - b[1]]
}

pub fn scale(a: Vec2, k: f64) -> Vec2 {
    [a[0] * k, a[1] * k]
}

pub fn norm(a: Vec2) -> f64 {
    a[0].hypot(a[1])
}

pub fn dist(a: Vec2, b: Vec2) -> f64 {
    norm(sub(a, b))
}

pub fn dir(angle: f64) -> Vec2 {
    [angle.cos(), angle.sin()]
}

/// Wraps an angle to (-pi, pi].
pub fn wrap(angle: f64) -> f64 {
    let a = angle.rem_euclid(std::f64::consts::TAU);
    if a > std::f64::consts::PI { a - std::f64::consts::TAU } else { a }
}

/// A polyline sampled about every `SPACING` metres, with cumulative arc length.
#[derive(Clone, Debug)]
pub struct Path {
    pub points: Vec<Vec2>,
    pub s: Vec<f64>,
}

/// WOMD samples map polylines about every 0.5 m.
pub const SPACING: f64 = 0.5;

impl Path {
    /// Resamples `points` at `SPACING`, keeping both end points.
    pub fn new(points: &[Vec2]) -> Self {
        let mut out = vec![points[0]];
        let mut carried = 0.0;
        for w in points.windows(2) {
            let seg = dist(w[0], w[1]);
            if seg == 0.0 {
                continue;
            }
            let mut s = SPACING - carried;
            while s < seg {
                out.push(add(w[0], scale(sub(w[1], w[0]), s / seg)));
                s += SPACING;
            }
            carried = seg - (s - SPACING);
        }
        let last = *points.last().expect("a path has points");
        if dist(*out.last().expect("one point"), last) > 1e-3 {
            out.push(last);
        }
        Self::from_sampled(out)
    }

    fn from_sampled(points: Vec<Vec2>) -> Self {
        let mut s = Vec::with_capacity(points.len());
        let mut total = 0.0;
        for (i, p) in points.iter().enumerate() {
            if i > 0 {
                total += dist(points[i - 1], *p);
            }
            s.push(total);
        }
        Path { points, s }
    }

    /// Joins paths end to start (a shared joint point is kept once).
    pub fn concat(parts: &[&Path]) -> Self {
        let mut points: Vec<Vec2> = Vec::new();
        for part in parts {
            let skip = usize::from(points.last().is_some_and(|last| dist(*last, part.points[0]) < 1e-6));
            points.extend_from_slice(&part.points[skip..]);
        }
        Self::from_sampled(points)
    }

    pub fn length(&self) -> f64 {
        *self.s.last().expect("a path has points")
    }

    fn segment(&self, s: f64) -> usize {
        match self.s.binary_search_by(|v| v.total_cmp(&s)) {
            Ok(i) => i.min(self.points.len().saturating_sub(2)),
            Err(i) => i.saturating_sub(1).min(self.points.len().saturating_sub(2)),
        }
    }

    /// Position at arc length `s` (clamped to the path; extrapolated linearly past its end).
    pub fn at(&self, s: f64) -> Vec2 {
        if self.points.len() == 1 {
            return self.points[0];
        }
        let i = self.segment(s);
        let (a, b) = (self.points[i], self.points[i + 1]);
        let len = self.s[i + 1] - self.s[i];
        let t = if len > 0.0 { (s - self.s[i]) / len } else { 0.0 };
        let t = if i == 0 { t.max(0.0) } else { t };
        add(a, scale(sub(b, a), t))
    }

    /// Tangent direction (radians) at arc length `s`.
    pub fn heading(&self, s: f64) -> f64 {
        if self.points.len() == 1 {
            return 0.0;
        }
        let i = self.segment(s);
        let d = sub(self.points[i + 1], self.points[i]);
        d[1].atan2(d[0])
    }

    /// Absolute curvature (1/m) around `s`, from the heading change over 2 m.
    pub fn curvature(&self, s: f64) -> f64 {
        let (a, b) = ((s - 1.0).max(0.0), (s + 1.0).min(self.length()));
        if b - a < 0.5 {
            return 0.0;
        }
        wrap(self.heading(b) - self.heading(a)).abs() / (b - a)
    }

    /// The path offset sideways by `d` (positive: to the left of travel).
    pub fn offset(&self, d: f64) -> Path {
        let n = self.points.len();
        let points: Vec<Vec2> = (0..n)
            .map(|i| {
                let (a, b) = (self.points[i.saturating_sub(1)], self.points[(i + 1).min(n - 1)]);
                let t = sub(b, a);
                let len = norm(t).max(1e-9);
                add(self.points[i], [-t[1] / len * d, t[0] / len * d])
            })
            .collect();
        Path::new(&points)
    }

    pub fn reversed(&self) -> Path {
        let mut points = self.points.clone();
        points.reverse();
        Self::from_sampled(points)
    }

    /// The part of the path between arc lengths `a` and `b`.
    pub fn slice(&self, a: f64, b: f64) -> Path {
        let mut points = vec![self.at(a)];
        points.extend(self.points.iter().zip(&self.s).filter(|(_, s)| **s > a && **s < b).map(|(p, _)| *p));
        points.push(self.at(b));
        Path::new(&points)
    }
}

/// A cubic Bezier from `p0` leaving along `h0` to `p3` arriving along `h3`, as a path.
pub fn bezier(p0: Vec2, h0: f64, p3: Vec2, h3: f64) -> Path {
    let d = dist(p0, p3) * 0.4;
    let p1 = add(p0, scale(dir(h0), d));
    let p2 = sub(p3, scale(dir(h3), d));
    let n = ((dist(p0, p3) / SPACING) as usize * 4).max(8);
    let points: Vec<Vec2> = (0..=n)
        .map(|k| {
            let t = k as f64 / n as f64;
            let u = 1.0 - t;
            let w = [u * u * u, 3.0 * u * u * t, 3.0 * u * t * t, t * t * t];
            [
                w[0] * p0[0] + w[1] * p1[0] + w[2] * p2[0] + w[3] * p3[0],
                w[0] * p0[1] + w[1] * p1[1] + w[2] * p2[1] + w[3] * p3[1],
            ]
        })
        .collect();
    Path::new(&points)
}

/// An arc-shaped spine from `start` along `heading`, bending with curvature `kappa`.
pub fn arc(start: Vec2, heading: f64, kappa: f64, length: f64) -> Path {
    let n = (length / SPACING).ceil() as usize;
    let points: Vec<Vec2> = (0..=n)
        .map(|k| {
            let s = length * k as f64 / n as f64;
            if kappa.abs() < 1e-9 {
                add(start, scale(dir(heading), s))
            } else {
                let r = 1.0 / kappa;
                let phi = heading + kappa * s;
                [start[0] + r * (phi.sin() - heading.sin()), start[1] - r * (phi.cos() - heading.cos())]
            }
        })
        .collect();
    Path::new(&points)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resampled_path_has_half_metre_spacing() {
        let p = Path::new(&[[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]);
        assert!((p.length() - 20.0).abs() < 1e-9);
        for w in p.points.windows(2) {
            assert!(dist(w[0], w[1]) <= SPACING + 1e-9);
        }
        assert_eq!(p.at(15.0), [10.0, 5.0]);
    }

    #[test]
    fn arc_has_the_requested_curvature() {
        let p = arc([0.0, 0.0], 0.0, 0.02, 50.0);
        assert!((p.curvature(25.0) - 0.02).abs() < 2e-3);
        assert!((wrap(p.heading(49.0) - 1.0)).abs() < 0.03);
    }
}
