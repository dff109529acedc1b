//! Which frames' POS headings are 180° off, decided from the relative heading state of each
//! verified pair (`matching::MatchStats::relative_heading_flip`), using only pairs that decide
//! it by a clear margin (`matches/heading_flips.json`).

use serde::{Deserialize, Serialize};

use super::matching::{decisive_inliers, MatchConfig, PairMatches};
use super::pairs::FrameGeometry;

/// Frames whose POS heading is off by about 180° (`matches/heading_flips.json`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct HeadingFlips {
    /// Frames turned: the image content says so by a clear margin, consistently.
    pub flipped: Vec<String>,
    /// Decisive pairs (see `MatchStats::heading_decisive`) that agree / disagree with the
    /// frames' final states.
    pub consistent_pairs: usize,
    pub conflicting_pairs: usize,
    /// Frames whose pairs disagree about their heading: left as given, named here.
    #[serde(default)]
    pub undecided: Vec<String>,
    /// Verified pairs whose heading evidence was too weak to count (matches kept only when
    /// they agree with the final states).
    #[serde(default)]
    pub weak_pairs: usize,
}

/// Decides which frames' POS headings are 180° off from the relative heading state of each
/// verified pair (`MatchStats::relative_heading_flip`), using only pairs that decide it by a
/// clear margin. Per connected component of those pairs, a two-colouring gives each frame a
/// state; a component whose decisive pairs contradict each other is left as given (its frames
/// listed as undecided). Otherwise the strictly smaller class is taken as turned (the POS is
/// mostly right) — and only when at least two decisive pairs link it to the rest, so that one
/// chance alignment on repetitive ground never turns a correct frame.
pub fn heading_flips(frames: &[FrameGeometry], res: &[PairMatches], cfg: &MatchConfig) -> HeadingFlips {
    let n = frames.len();
    let decisive = decisive_inliers(cfg);
    let mut adj: Vec<Vec<(usize, bool)>> = vec![Vec::new(); n];
    let mut out = HeadingFlips::default();
    for m in res.iter().filter(|m| m.stats.verified) {
        match m.stats.relative_heading_flip() {
            Some(flip) if m.stats.heading_decisive(decisive) => {
                adj[m.a].push((m.b, flip));
                adj[m.b].push((m.a, flip));
            }
            _ => out.weak_pairs += 1,
        }
    }
    let mut state: Vec<Option<bool>> = vec![None; n];
    let mut turned = vec![false; n];
    for start in 0..n {
        if state[start].is_some() || adj[start].is_empty() {
            continue;
        }
        // Breadth-first two-colouring of one connected component.
        let mut comp = vec![start];
        state[start] = Some(false);
        let mut k = 0;
        let mut contradicted = false;
        while k < comp.len() {
            let u = comp[k];
            k += 1;
            for &(v, flip) in &adj[u] {
                let want = state[u].unwrap_or(false) ^ flip;
                match state[v] {
                    None => {
                        state[v] = Some(want);
                        comp.push(v);
                    }
                    Some(sv) => contradicted |= sv != want,
                }
            }
        }
        let minority_is_true = {
            let t = comp.iter().filter(|&&u| state[u] == Some(true)).count();
            match (2 * t).cmp(&comp.len()) {
                std::cmp::Ordering::Less => Some(true),
                std::cmp::Ordering::Greater => Some(false),
                std::cmp::Ordering::Equal => None,
            }
        };
        // Contradicting pairs, or an even split (no majority to trust): the component is left
        // as given, every frame keeping its POS heading, and named.
        let minority = match minority_is_true {
            Some(m) if !contradicted => m,
            _ => {
                out.undecided.extend(comp.iter().map(|&u| frames[u].name.clone()));
                continue;
            }
        };
        let links = comp
            .iter()
            .filter(|&&u| state[u] == Some(minority))
            .flat_map(|&u| adj[u].iter().filter(|(v, _)| state[*v] != Some(minority)))
            .count();
        for &u in &comp {
            let t = state[u] == Some(minority);
            turned[u] = t && links >= 2;
            state[u] = Some(turned[u]);
        }
    }
    for (u, edges) in adj.iter().enumerate() {
        for &(v, flip) in edges {
            if u < v {
                if (turned[u] != turned[v]) == flip {
                    out.consistent_pairs += 1;
                } else {
                    out.conflicting_pairs += 1;
                }
            }
        }
    }
    out.flipped = (0..n).filter(|&u| turned[u]).map(|u| frames[u].name.clone()).collect();
    out.flipped.sort();
    out.undecided.sort();
    out
}

/// Whether a verified pair's matches agree with the frames' final heading states: a pair
/// matched under a relative heading the frames do not have found chance alignments.
pub fn pair_agrees_with_headings(m: &PairMatches, frames: &[FrameGeometry], flips: &HeadingFlips) -> bool {
    let is_turned = |i: usize| flips.flipped.binary_search(&frames[i].name).is_ok();
    m.stats.relative_heading_flip().is_none_or(|f| f == (is_turned(m.a) ^ is_turned(m.b)))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::frontend::matching::MatchStats;
    use crate::geometry::{Camera, CameraPose, Mat3, Vec3};

    fn frames(n: usize) -> Vec<FrameGeometry> {
        (0..n)
            .map(|i| FrameGeometry {
                name: format!("f{i}"),
                camera: Camera::pinhole(100, 100, 0.01, 10.0),
                pose: CameraPose { center_m: Vec3::new(i as f64, 0.0, 100.0), cam_to_ground: Mat3::identity() },
            })
            .collect()
    }

    /// A verified pair whose coarse pass found the relative heading `turned` with `inliers`
    /// (the other state with `other`).
    pub(crate) fn pair(a: usize, b: usize, turned: bool, inliers: usize, other: Option<usize>) -> PairMatches {
        let mut stats = MatchStats { verified: true, ..Default::default() };
        stats.prediction_correction = Some([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
        stats.heading_flipped = [false, turned];
        if turned {
            (stats.coarse_inliers_turned, stats.coarse_inliers_same) = (Some(inliers), other);
        } else {
            (stats.coarse_inliers_same, stats.coarse_inliers_turned) = (Some(inliers), other);
        }
        PairMatches { a, b, matches: vec![(0, 0); 20], stats }
    }

    #[test]
    fn a_frame_is_turned_only_with_consistent_evidence_from_two_pairs() {
        let cfg = MatchConfig::default(); // decisive from 30 coarse inliers, margin 2×
        let f = frames(6);
        let chain: Vec<PairMatches> = (0..4).map(|i| pair(i, i + 1, false, 100, None)).collect();
        // One chance alignment on repetitive ground says f5 is turned: not enough.
        let mut res = chain.clone();
        res.push(pair(4, 5, true, 80, None));
        let h = heading_flips(&f, &res, &cfg);
        assert!(h.flipped.is_empty() && h.undecided.is_empty(), "{h:?}");
        // A second independent pair agrees: f5 is turned, and both pairs are consistent.
        res.push(pair(3, 5, true, 60, Some(10)));
        let h = heading_flips(&f, &res, &cfg);
        assert_eq!(h.flipped, ["f5"]);
        assert_eq!((h.consistent_pairs, h.conflicting_pairs), (6, 0));
        // Weak pairs (below 30 inliers, or without a 2× margin over the other state) do not vote.
        let mut weak = chain.clone();
        weak.push(pair(4, 5, true, 29, None));
        weak.push(pair(3, 5, true, 60, Some(31)));
        let h = heading_flips(&f, &weak, &cfg);
        assert!(h.flipped.is_empty() && h.weak_pairs == 2, "{h:?}");
        // Contradicting decisive pairs: the component is left as given and named.
        let mut bad = res.clone();
        bad.push(pair(0, 2, true, 90, None));
        let h = heading_flips(&f, &bad, &cfg);
        assert!(h.flipped.is_empty(), "{h:?}");
        assert_eq!(h.undecided, ["f0", "f1", "f2", "f3", "f4", "f5"]);
        // An even split has no majority to trust.
        let h = heading_flips(&frames(2), &[pair(0, 1, true, 200, None)], &cfg);
        assert!(h.flipped.is_empty() && h.undecided == ["f0", "f1"], "{h:?}");
        // Matches of a pair matched under a relative heading the frames do not have are left out.
        let flips = heading_flips(&f, &res, &cfg);
        assert!(pair_agrees_with_headings(&res[5], &f, &flips));
        assert!(!pair_agrees_with_headings(&pair(1, 2, true, 40, None), &f, &flips));
    }
}
