//! The track's geometry: a closed centre line generated from a seed, its arc lengths,
//! curvatures and edges, and where a point sits relative to it.

use std::f64::consts::PI;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::config::TrackConfig;

/// A closed centre line with its arc lengths, curvatures and edges.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    /// Centre-line points; segment `i` runs from point `i` to point `(i + 1) % n`.
    pub centre: Vec<[f64; 2]>,
    /// Arc length from point 0 to point `i`; `cum_s[n]` is the track length.
    pub cum_s: Vec<f64>,
    /// Signed curvature at each point, 1/m (positive = bending left).
    pub curvature: Vec<f64>,
    /// Left edge, `centre + w·n̂` with `n̂` the left unit normal.
    pub left: Vec<[f64; 2]>,
    /// Right edge, `centre − w·n̂`.
    pub right: Vec<[f64; 2]>,
    /// Half-width `w`, m.
    pub half_width: f64,
}

/// Where a point sits relative to the centre line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    /// Index of the nearest segment.
    pub segment: usize,
    /// Arc length of the nearest centre-line point, m, in `[0, length)`.
    pub s: f64,
    /// Signed distance from the centre line, m (positive = left of it).
    pub cross: f64,
    /// Direction of the nearest segment, rad.
    pub heading: f64,
}

pub(super) fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

pub(super) fn cross2(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}

pub(super) fn dot2(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

/// Wraps an angle into `(-π, π]`.
pub(super) fn wrap_angle(a: f64) -> f64 {
    let mut a = a % (2.0 * PI);
    if a > PI {
        a -= 2.0 * PI;
    } else if a <= -PI {
        a += 2.0 * PI;
    }
    a
}

impl Track {
    /// Generates the loop for `seed`: random harmonic amplitudes and phases, sampled at
    /// `points` equally spaced polar angles. If a bend is too sharp — the inner edge would fold
    /// over (radius of curvature below twice the half-width), or the car could not take it
    /// with 2/3 of its steering (radius below `1.5 · L / tan δ_max`) — the wobble is shrunk by
    /// 20 % and the same harmonics are tried again, so every seed yields a drivable track.
    pub fn generate(seed: u64, config: &TrackConfig) -> Track {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let harmonics: Vec<(f64, f64, f64)> = (2..=config.max_harmonic.max(2))
            .map(|k| {
                let k = f64::from(k);
                let amp = rng.random_range(0.0..1.0) / k.sqrt();
                let phase = rng.random_range(0.0..2.0 * PI);
                (k, amp, phase)
            })
            .collect();
        let peak: f64 = harmonics.iter().map(|h| h.1).sum::<f64>().max(1e-9);
        let mut wobble = config.radius_wobble;
        let turning_radius = config.wheelbase / config.max_steer_angle.tan();
        let limit = (1.0 / (2.0 * config.half_width)).min(1.0 / (1.5 * turning_radius));
        loop {
            let track = Track::from_harmonics(&harmonics, wobble / peak, config);
            let sharpest = track.curvature.iter().fold(0.0f64, |m, k| m.max(k.abs()));
            if sharpest <= limit || wobble < 1e-3 {
                return track;
            }
            wobble *= 0.8;
        }
    }

    fn from_harmonics(harmonics: &[(f64, f64, f64)], scale: f64, config: &TrackConfig) -> Track {
        let n = config.points.max(16);
        let centre: Vec<[f64; 2]> = (0..n)
            .map(|i| {
                let phi = 2.0 * PI * i as f64 / n as f64;
                let wobble: f64 = harmonics
                    .iter()
                    .map(|&(k, a, p)| a * (k * phi + p).cos())
                    .sum();
                let r = config.mean_radius * (1.0 + scale * wobble);
                [r * phi.cos(), r * phi.sin()]
            })
            .collect();
        let seg_len: Vec<f64> = (0..n)
            .map(|i| {
                let d = sub(centre[(i + 1) % n], centre[i]);
                dot2(d, d).sqrt()
            })
            .collect();
        let mut cum_s = Vec::with_capacity(n + 1);
        cum_s.push(0.0);
        for len in &seg_len {
            let last = *cum_s.last().expect("starts non-empty");
            cum_s.push(last + len);
        }
        let seg_dir: Vec<f64> = (0..n)
            .map(|i| {
                let d = sub(centre[(i + 1) % n], centre[i]);
                d[1].atan2(d[0])
            })
            .collect();
        let mut curvature = Vec::with_capacity(n);
        let mut left = Vec::with_capacity(n);
        let mut right = Vec::with_capacity(n);
        let w = config.half_width;
        for i in 0..n {
            let prev = (i + n - 1) % n;
            // κ ≈ turning angle / mean length of the two segments meeting at point i.
            let turn = wrap_angle(seg_dir[i] - seg_dir[prev]);
            curvature.push(turn / (0.5 * (seg_len[i] + seg_len[prev])));
            let mid = seg_dir[prev] + 0.5 * turn;
            let normal = [-mid.sin(), mid.cos()];
            let p = centre[i];
            left.push([p[0] + w * normal[0], p[1] + w * normal[1]]);
            right.push([p[0] - w * normal[0], p[1] - w * normal[1]]);
        }
        Track {
            centre,
            cum_s,
            curvature,
            left,
            right,
            half_width: w,
        }
    }

    /// Number of centre-line points (and segments).
    pub fn len(&self) -> usize {
        self.centre.len()
    }

    /// Always false: a track has at least 16 points.
    pub fn is_empty(&self) -> bool {
        self.centre.is_empty()
    }

    /// Length of the centre line, m.
    pub fn length(&self) -> f64 {
        self.cum_s[self.len()]
    }

    /// Nearest point of the centre line to `q`, searching segments within `window` of `hint`
    /// (the whole loop when `window` covers it).
    pub fn project(&self, q: [f64; 2], hint: usize, window: usize) -> Projection {
        let n = self.len();
        let window = window.min(n / 2);
        let mut best = (f64::INFINITY, 0usize, 0.0f64);
        for off in 0..=2 * window {
            let i = (hint + n + off - window) % n;
            let a = self.centre[i];
            let d = sub(self.centre[(i + 1) % n], a);
            let len2 = dot2(d, d).max(1e-12);
            let t = (dot2(sub(q, a), d) / len2).clamp(0.0, 1.0);
            let foot = [a[0] + t * d[0], a[1] + t * d[1]];
            let e = sub(q, foot);
            let dist2 = dot2(e, e);
            if dist2 < best.0 {
                best = (dist2, i, t);
            }
        }
        let (dist2, i, t) = best;
        let a = self.centre[i];
        let d = sub(self.centre[(i + 1) % n], a);
        let side = cross2(d, sub(q, a));
        let len = self.cum_s[i + 1] - self.cum_s[i];
        Projection {
            segment: i,
            s: (self.cum_s[i] + t * len) % self.length(),
            cross: dist2.sqrt().copysign(if side == 0.0 { 1.0 } else { side }),
            heading: d[1].atan2(d[0]),
        }
    }

    /// Index of the segment containing arc length `s` (taken modulo the length).
    pub fn segment_at(&self, s: f64) -> usize {
        let s = s.rem_euclid(self.length());
        let idx = self.cum_s.partition_point(|&c| c <= s);
        idx.saturating_sub(1).min(self.len() - 1)
    }

    /// The centre-line point at arc length `s` (modulo the length), linearly interpolated.
    pub fn point_at(&self, s: f64) -> [f64; 2] {
        let s = s.rem_euclid(self.length());
        let i = self.segment_at(s);
        let a = self.centre[i];
        let b = self.centre[(i + 1) % self.len()];
        let len = (self.cum_s[i + 1] - self.cum_s[i]).max(1e-12);
        let t = ((s - self.cum_s[i]) / len).clamp(0.0, 1.0);
        [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]
    }

    /// Distance along direction `dir` (unit) from `q` to the first edge crossing, looking at
    /// edge segments within `window` of segment `hint`; `None` when nothing is hit.
    ///
    /// Ray `q + t·d` meets edge segment `a + u·r` where, with `w = a − q`,
    /// `t = (w × r) / (d × r)` and `u = (w × d) / (d × r)`; a hit needs `t ≥ 0`, `0 ≤ u ≤ 1`.
    pub fn ray_distance(
        &self,
        q: [f64; 2],
        dir: [f64; 2],
        hint: usize,
        window: usize,
    ) -> Option<f64> {
        let n = self.len();
        let window = window.min(n / 2);
        let mut best: Option<f64> = None;
        for edge in [&self.left, &self.right] {
            for off in 0..=2 * window {
                let i = (hint + n + off - window) % n;
                let a = edge[i];
                let r = sub(edge[(i + 1) % n], a);
                let denom = cross2(dir, r);
                if denom.abs() < 1e-12 {
                    continue;
                }
                let w = sub(a, q);
                let t = cross2(w, r) / denom;
                let u = cross2(w, dir) / denom;
                if t >= 0.0 && (0.0..=1.0).contains(&u) && best.is_none_or(|b| t < b) {
                    best = Some(t);
                }
            }
        }
        best
    }
}
