//! Boxes for the overlap rate: oriented rectangles and whether two intersect with area > 0.

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OrientedBox {
    pub x: f64,
    pub y: f64,
    pub heading: f64,
    pub length: f64,
    pub width: f64,
}

impl OrientedBox {
    fn corners(&self) -> [(f64, f64); 4] {
        let (c, s) = (self.heading.cos(), self.heading.sin());
        let (l, w) = (self.length / 2.0, self.width / 2.0);
        [(l, w), (-l, w), (-l, -w), (l, -w)].map(|(dx, dy)| (self.x + dx * c - dy * s, self.y + dx * s + dy * c))
    }
}

fn area(poly: &[(f64, f64)]) -> f64 {
    let n = poly.len();
    (0..n)
        .map(|i| {
            let (a, b) = (poly[i], poly[(i + 1) % n]);
            a.0 * b.1 - b.0 * a.1
        })
        .sum::<f64>()
        / 2.0
}

/// The area of the intersection of two oriented boxes (Sutherland-Hodgman clipping of one
/// convex polygon by the other).
pub fn intersection_area(a: &OrientedBox, b: &OrientedBox) -> f64 {
    let mut poly: Vec<(f64, f64)> = a.corners().to_vec();
    let clip = b.corners();
    for i in 0..4 {
        let (p, q) = (clip[i], clip[(i + 1) % 4]);
        let inside = |v: (f64, f64)| (q.0 - p.0) * (v.1 - p.1) - (q.1 - p.1) * (v.0 - p.0) >= 0.0;
        let cross = |u: (f64, f64), v: (f64, f64)| {
            let (a1, b1) = (q.1 - p.1, p.0 - q.0);
            let c1 = a1 * p.0 + b1 * p.1;
            let (a2, b2) = (v.1 - u.1, u.0 - v.0);
            let c2 = a2 * u.0 + b2 * u.1;
            let det = a1 * b2 - a2 * b1;
            if det.abs() < 1e-12 { u } else { ((b2 * c1 - b1 * c2) / det, (a1 * c2 - a2 * c1) / det) }
        };
        let input = std::mem::take(&mut poly);
        for j in 0..input.len() {
            let (cur, prev) = (input[j], input[(j + input.len() - 1) % input.len()]);
            match (inside(cur), inside(prev)) {
                (true, true) => poly.push(cur),
                (true, false) => {
                    poly.push(cross(prev, cur));
                    poly.push(cur);
                }
                (false, true) => poly.push(cross(prev, cur)),
                (false, false) => {}
            }
        }
        if poly.is_empty() {
            return 0.0;
        }
    }
    area(&poly).abs()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(x: f64, y: f64, heading: f64) -> OrientedBox {
        OrientedBox { x, y, heading, length: 2.0, width: 2.0 }
    }

    #[test]
    fn intersections_of_squares() {
        assert!((intersection_area(&unit(0.0, 0.0, 0.0), &unit(0.0, 0.0, 0.0)) - 4.0).abs() < 1e-9);
        assert!((intersection_area(&unit(0.0, 0.0, 0.0), &unit(1.0, 0.0, 0.0)) - 2.0).abs() < 1e-9);
        assert!((intersection_area(&unit(0.0, 0.0, 0.0), &unit(1.0, 1.0, 0.0)) - 1.0).abs() < 1e-9);
        assert_eq!(intersection_area(&unit(0.0, 0.0, 0.0), &unit(3.0, 0.0, 0.0)), 0.0);
        // Touching edges have no area.
        assert!(intersection_area(&unit(0.0, 0.0, 0.0), &unit(2.0, 0.0, 0.0)) < 1e-9);
        // A square turned 45 degrees inside a larger one's reach: the octagon of overlap.
        let turned = intersection_area(&unit(0.0, 0.0, 0.0), &unit(0.0, 0.0, std::f64::consts::FRAC_PI_4));
        assert!((turned - 8.0 * (2f64.sqrt() - 1.0)).abs() < 1e-9, "{turned}");
    }
}
