//! A static 2-D point index ("all points within a radius / within a box"), the only module
//! that uses `kiddo`, so its API churn stays here.
//!
//! Points are `[f64; 2]` in whatever frame the caller uses (pixels, ground metres); results
//! are the indices of the points in the slice the index was built from, in ascending order
//! (deterministic whatever the tree layout).

use kiddo::{Chebyshev, ImmutableKdTree, SquaredEuclidean};

/// Immutable 2-D index over a point set.
pub struct PointIndex2 {
    tree: Option<ImmutableKdTree<f64, 2>>,
    points: Vec<[f64; 2]>,
}

impl PointIndex2 {
    /// Builds the index. Non-finite points are kept in `points()` but never returned by queries.
    pub fn new(points: &[[f64; 2]]) -> Self {
        let finite: Vec<(u32, [f64; 2])> = points
            .iter()
            .enumerate()
            .filter(|(_, p)| p[0].is_finite() && p[1].is_finite())
            .map(|(i, p)| (i as u32, *p))
            .collect();
        let tree = if finite.is_empty() { None } else { ImmutableKdTree::new_from_entries(&finite).ok() };
        Self { tree, points: points.to_vec() }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    pub fn points(&self) -> &[[f64; 2]] {
        &self.points
    }

    /// Indices of all points with Euclidean distance `<= radius` from `center`, ascending.
    pub fn within_radius(&self, center: [f64; 2], radius: f64) -> Vec<usize> {
        let Some(tree) = &self.tree else {
            return Vec::new();
        };
        if !(radius >= 0.0) || !center[0].is_finite() || !center[1].is_finite() {
            return Vec::new();
        }
        let mut out: Vec<usize> = tree
            .query(&center)
            .within::<SquaredEuclidean<f64>>(radius * radius)
            .unsorted()
            .execute()
            .into_iter()
            .map(|r| r.item as usize)
            .collect();
        out.sort_unstable();
        out
    }

    /// Indices of the `n` points nearest to `center` (fewer when the index holds fewer), nearest
    /// first; ties in distance by ascending index.
    pub fn nearest_n(&self, center: [f64; 2], n: usize) -> Vec<usize> {
        let (Some(tree), Some(n)) = (&self.tree, std::num::NonZeroUsize::new(n)) else {
            return Vec::new();
        };
        if !center[0].is_finite() || !center[1].is_finite() {
            return Vec::new();
        }
        let mut found: Vec<(f64, usize)> = tree
            .query(&center)
            .nearest_n::<SquaredEuclidean<f64>>(n)
            .execute()
            .into_iter()
            .map(|r| (r.distance, r.item as usize))
            .collect();
        found.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        found.into_iter().map(|(_, i)| i).collect()
    }

    /// Indices of all points inside the closed axis-aligned box `[min, max]`, ascending.
    pub fn within_box(&self, min: [f64; 2], max: [f64; 2]) -> Vec<usize> {
        let Some(tree) = &self.tree else {
            return Vec::new();
        };
        if !(min[0] <= max[0] && min[1] <= max[1]) || min.iter().chain(max.iter()).any(|v| !v.is_finite()) {
            return Vec::new();
        }
        // A Chebyshev ball is a square: query the square around the box, keep what is inside.
        let center = [0.5 * (min[0] + max[0]), 0.5 * (min[1] + max[1])];
        let half = 0.5 * (max[0] - min[0]).max(max[1] - min[1]);
        let mut out: Vec<usize> = tree
            .query(&center)
            .within::<Chebyshev<f64>>(half)
            .unsorted()
            .execute()
            .into_iter()
            .map(|r| r.item as usize)
            .filter(|&i| {
                let p = self.points[i];
                p[0] >= min[0] && p[0] <= max[0] && p[1] >= min[1] && p[1] <= max[1]
            })
            .collect();
        out.sort_unstable();
        out
    }

    /// Indices of all points within Euclidean distance `radius` of the segment `a`–`b`,
    /// ascending. The segment is covered by square queries of side about `4 × radius`, so a
    /// long, oblique segment does not scan its whole bounding box.
    pub fn within_segment(&self, a: [f64; 2], b: [f64; 2], radius: f64) -> Vec<usize> {
        let Some(tree) = &self.tree else {
            return Vec::new();
        };
        if !(radius >= 0.0) || a.iter().chain(b.iter()).any(|v| !v.is_finite()) {
            return Vec::new();
        }
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let len = dx.hypot(dy);
        let pieces = ((len / (2.0 * radius).max(1e-9)).ceil() as usize).clamp(1, 10_000);
        let r2 = radius * radius;
        let mut out = Vec::new();
        for k in 0..pieces {
            let (t0, t1) = (k as f64 / pieces as f64, (k + 1) as f64 / pieces as f64);
            let tm = 0.5 * (t0 + t1);
            let center = [a[0] + tm * dx, a[1] + tm * dy];
            let half = radius + 0.5 * (t1 - t0) * len;
            for r in tree.query(&center).within::<Chebyshev<f64>>(half).unsorted().execute() {
                let (t, d2) = nearest_on_segment(self.points[r.item as usize], a, b);
                // Each point belongs to the piece holding its nearest segment point, so a point
                // seen by two overlapping squares is reported once.
                let own = (t >= t0 && t < t1) || (k + 1 == pieces && t >= t1);
                if own && d2 <= r2 {
                    out.push(r.item as usize);
                }
            }
        }
        out.sort_unstable();
        out
    }
}

/// The nearest point of segment `a`–`b` to `p`: its parameter `t` in [0, 1] along the segment
/// and the squared distance to it.
pub fn nearest_on_segment(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> (f64, f64) {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 { (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0) } else { 0.0 };
    (t, (p[0] - a[0] - t * dx).powi(2) + (p[1] - a[1] - t * dy).powi(2))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn brute_radius(p: &[[f64; 2]], c: [f64; 2], r: f64) -> Vec<usize> {
        (0..p.len()).filter(|&i| (p[i][0] - c[0]).hypot(p[i][1] - c[1]) <= r).collect()
    }

    #[test]
    fn radius_and_box_queries_match_brute_force() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let pts: Vec<[f64; 2]> =
            (0..3000).map(|_| [rng.random_range(0.0..4000.0), rng.random_range(0.0..3000.0)]).collect();
        let idx = PointIndex2::new(&pts);
        assert_eq!(idx.len(), 3000);
        for _ in 0..50 {
            let c = [rng.random_range(-100.0..4100.0), rng.random_range(-100.0..3100.0)];
            let r = rng.random_range(0.0..300.0);
            assert_eq!(idx.within_radius(c, r), brute_radius(&pts, c, r));
            let min = [c[0] - r, c[1] - 0.3 * r];
            let max = [c[0] + 0.5 * r, c[1] + 2.0 * r];
            let brute: Vec<usize> = (0..pts.len())
                .filter(|&i| pts[i][0] >= min[0] && pts[i][0] <= max[0] && pts[i][1] >= min[1] && pts[i][1] <= max[1])
                .collect();
            assert_eq!(idx.within_box(min, max), brute);
        }
    }

    #[test]
    fn nearest_n_matches_brute_force() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let pts: Vec<[f64; 2]> =
            (0..2000).map(|_| [rng.random_range(0.0..1000.0), rng.random_range(0.0..800.0)]).collect();
        let idx = PointIndex2::new(&pts);
        for _ in 0..50 {
            let c = [rng.random_range(-50.0..1050.0), rng.random_range(-50.0..850.0)];
            let mut brute: Vec<(f64, usize)> =
                (0..pts.len()).map(|i| ((pts[i][0] - c[0]).powi(2) + (pts[i][1] - c[1]).powi(2), i)).collect();
            brute.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            let want: Vec<usize> = brute.iter().take(9).map(|b| b.1).collect();
            assert_eq!(idx.nearest_n(c, 9), want);
        }
        assert_eq!(PointIndex2::new(&pts[..3]).nearest_n([0.0, 0.0], 9).len(), 3);
        assert!(idx.nearest_n([f64::NAN, 0.0], 3).is_empty() && idx.nearest_n([0.0, 0.0], 0).is_empty());
    }

    #[test]
    fn segment_queries_match_brute_force() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let pts: Vec<[f64; 2]> =
            (0..4000).map(|_| [rng.random_range(0.0..4000.0), rng.random_range(0.0..3000.0)]).collect();
        let idx = PointIndex2::new(&pts);
        let dist = |p: [f64; 2], a: [f64; 2], b: [f64; 2]| {
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let l2 = dx * dx + dy * dy;
            let t = if l2 > 0.0 { (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / l2).clamp(0.0, 1.0) } else { 0.0 };
            (p[0] - a[0] - t * dx).hypot(p[1] - a[1] - t * dy)
        };
        for n in 0..60 {
            let a = [rng.random_range(-200.0..4200.0), rng.random_range(-200.0..3200.0)];
            // Long oblique, short and zero-length segments.
            let b = match n % 3 {
                0 => [rng.random_range(-200.0..4200.0), rng.random_range(-200.0..3200.0)],
                1 => [a[0] + rng.random_range(-30.0..30.0), a[1] + rng.random_range(-30.0..30.0)],
                _ => a,
            };
            let r = rng.random_range(0.5..150.0);
            let brute: Vec<usize> = (0..pts.len()).filter(|&i| dist(pts[i], a, b) <= r).collect();
            assert_eq!(idx.within_segment(a, b, r), brute, "segment {a:?}–{b:?}, radius {r}");
        }
        assert!(idx.within_segment([0.0, 0.0], [f64::NAN, 1.0], 10.0).is_empty());
    }

    #[test]
    fn empty_and_degenerate_inputs() {
        let idx = PointIndex2::new(&[]);
        assert!(idx.is_empty());
        assert!(idx.within_radius([0.0, 0.0], 10.0).is_empty());
        let idx = PointIndex2::new(&[[1.0, 1.0], [f64::NAN, 0.0], [1.0, 1.0]]);
        assert_eq!(idx.within_radius([1.0, 1.0], 0.0), vec![0, 2], "inclusive radius, duplicates kept");
        assert!(idx.within_radius([1.0, 1.0], -1.0).is_empty());
        assert!(idx.within_box([2.0, 2.0], [0.0, 0.0]).is_empty(), "inverted box");
        assert_eq!(idx.within_box([1.0, 1.0], [1.0, 1.0]), vec![0, 2]);
    }
}
