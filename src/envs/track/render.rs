//! Egocentric top-down grayscale image of the `track` simulator, like CarRacing's screen.
//!
//! The image is `height × width` pixels, row-major, row 0 = farthest ahead, column 0 = the
//! car's far left. The car sits at the bottom-centre facing up: the view is the rectangle
//! `forward ∈ [-behind_m, ahead_m]`, `lateral ∈ [-span_m/2, span_m/2]` of the car's frame
//! (forward = heading, lateral positive = left). A pixel is sampled at its centre and is
//!
//! * `1.0` on the road: distance from the pixel centre to the centre-line polyline ≤
//!   `half_width` — exactly the simulator's own on-track rule (`|cross| ≤ half_width`,
//!   `cross` being the distance to the nearest centre-line segment), so "the car is on the
//!   road" and "the car's pixel is white" agree;
//! * `0.0` off it;
//! * `0.5` on an optional centre stripe (`ViewConfig::centre_stripe_m`), **off by default**.
//!   Reason: the track module's design is that the learner never sees the centre line, only
//!   what a car's own sensors would; a painted centre stripe hands the learner the expert's
//!   privileged reference (pure pursuit steers onto exactly that line), which shrinks the
//!   behaviour-cloning vs DAgger gap the simulator is tuned to show. The road edges already
//!   define the centre implicitly. The stripe is there for experiments (and it is a handy
//!   visual check of the geometry); at 48×48 it needs ≥ ~1 pixel (≥ 0.6 m) to show at all.
//!
//! No car sprite is drawn: the car is always at the same pixel, so it would carry no
//! information. Speed is not in the image; append `speed / max_speed` as a scalar if needed.
//!
//! # Default view (and why)
//! 48×48 pixels over 28 m × 28 m: 26 m ahead, 2 m behind, 14 m either side, 0.583 m/pixel
//! (0.29 m/pixel at 96×96). The road (3.5 m wide) is 6 pixels wide at 48×48, 12 at 96×96.
//! 26 m ahead covers the expert's speed preview (`TrackConfig::speed_preview` = 25 m: its
//! throttle depends on the sharpest bend within 25 m, so a learner that is to imitate it must
//! see that far), its pure-pursuit lookahead (3 + 0.5·v ≤ 10 m) and nearly the ray range
//! (30 m); the 2 m behind show the car's lateral offset and heading relative to the road at
//! its own row. 14 m either side fits the tightest legal bend (radius ≥ 1.5·L/tan δ ≈ 6.9 m).
//!
//! # Cost
//! Every centre-line point is transformed into the car frame once (n = 400 by default), each
//! segment whose bounding box grown by `half_width` misses the view is dropped, and each
//! remaining segment's capsule (segment ⊕ disc of radius `half_width`) is rasterised over its
//! own pixel bounding box only, with an exact point-to-segment distance test. Typically ~45
//! segments survive and each tests ~60 pixels (48×48) or ~230 (96×96). No per-pixel search
//! over segments, no allocation ([`render_into`] writes a caller buffer).
//!
//! The full scan over all n points is deliberate: it is a few hundred multiply-adds, and it
//! stays exact where the loop comes back into view from far along the arc (something the
//! env's projection window, ±~40 segments ≈ ±31 m of arc, would not see). [`render_near_into`]
//! restricts to a window of segments around a hint for very long tracks. `TrackEnv` draws
//! its own car with `render_view` and `render_view_near_into`.

use super::geometry::Track;

/// Size and extent of the egocentric view.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewConfig {
    /// Image width, pixels (columns).
    pub width: usize,
    /// Image height, pixels (rows).
    pub height: usize,
    /// Metres visible ahead of the car (car to the top edge).
    pub ahead_m: f64,
    /// Metres visible behind the car (car to the bottom edge).
    pub behind_m: f64,
    /// Metres across the image, the car in the middle.
    pub span_m: f64,
    /// Full width, m, of a centre stripe drawn as 0.5; `None` (default) draws none.
    pub centre_stripe_m: Option<f64>,
}

impl Default for ViewConfig {
    fn default() -> Self {
        ViewConfig::square(48)
    }
}

impl ViewConfig {
    /// `pixels × pixels` over the default 28 m × 28 m (26 m ahead, 2 m behind).
    pub fn square(pixels: usize) -> Self {
        ViewConfig {
            width: pixels,
            height: pixels,
            ahead_m: 26.0,
            behind_m: 2.0,
            span_m: 28.0,
            centre_stripe_m: None,
        }
    }

    /// Number of values in an image, `width · height`.
    pub fn len(&self) -> usize {
        self.width * self.height
    }

    /// True when the image has no pixels.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Metres per pixel `(across, along)`.
    pub fn pixel_size(&self) -> (f64, f64) {
        (
            self.span_m / self.width as f64,
            (self.ahead_m + self.behind_m) / self.height as f64,
        )
    }

    /// The pixel `(row, col)` containing the car's reference point (`None` if outside).
    pub fn car_pixel(&self) -> Option<(usize, usize)> {
        let (px, py) = self.pixel_size();
        let r = (self.ahead_m / py).floor();
        let c = (0.5 * self.span_m / px).floor();
        (r >= 0.0 && (r as usize) < self.height && c >= 0.0 && (c as usize) < self.width)
            .then_some((r as usize, c as usize))
    }
}

/// Renders the view of a car at `(x, y)` heading `heading` (rad) into a new vector.
pub fn render(track: &Track, x: f64, y: f64, heading: f64, view: &ViewConfig) -> Vec<f32> {
    let mut out = vec![0.0; view.len()];
    render_into(track, x, y, heading, view, &mut out);
    out
}

/// Renders into `out` (length `width · height`, overwritten). Scans every segment.
pub fn render_into(
    track: &Track,
    x: f64,
    y: f64,
    heading: f64,
    view: &ViewConfig,
    out: &mut [f32],
) {
    let n = track.len();
    raster(track, x, y, heading, view, out, 0, n);
}

/// Like [`render_into`] but only segments `hint − window ..= hint + window` (mod n).
#[allow(clippy::too_many_arguments)]
pub fn render_near_into(
    track: &Track,
    x: f64,
    y: f64,
    heading: f64,
    hint: usize,
    window: usize,
    view: &ViewConfig,
    out: &mut [f32],
) {
    let n = track.len();
    if 2 * window + 1 >= n {
        raster(track, x, y, heading, view, out, 0, n);
    } else {
        raster(
            track,
            x,
            y,
            heading,
            view,
            out,
            (hint + n - window) % n,
            2 * window + 1,
        );
    }
}

/// Segments either side of the car's own that can reach into `view`: the view's farthest
/// corner plus the half-width, over the shortest segment, plus 2.
pub fn window_for(track: &Track, view: &ViewConfig) -> usize {
    let n = track.len();
    let shortest = (0..n)
        .map(|i| {
            let a = track.centre[i];
            let b = track.centre[(i + 1) % n];
            ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt()
        })
        .fold(f64::INFINITY, f64::min)
        .max(1e-3);
    let reach = view.ahead_m.max(view.behind_m).hypot(0.5 * view.span_m) + track.half_width;
    ((reach / shortest).ceil() as usize + 2).min(n / 2)
}

/// Core: `count` segments starting at `first` (mod n).
#[allow(clippy::too_many_arguments)]
fn raster(
    track: &Track,
    x: f64,
    y: f64,
    heading: f64,
    view: &ViewConfig,
    out: &mut [f32],
    first: usize,
    count: usize,
) {
    let (w, h) = (view.width, view.height);
    assert_eq!(
        out.len(),
        w * h,
        "image buffer must hold width × height values"
    );
    out.fill(0.0);
    if w == 0 || h == 0 {
        return;
    }
    let n = track.len();
    let hw = track.half_width;
    let hw2 = hw * hw;
    let stripe2 = view.centre_stripe_m.map(|s| (0.5 * s).powi(2));
    let (px, py) = view.pixel_size();
    let (inv_px, inv_py) = (1.0 / px, 1.0 / py);
    let half_span = 0.5 * view.span_m;
    let (sin, cos) = heading.sin_cos();
    // Car frame: f = forward, l = left.
    let to_car = |p: [f64; 2]| -> (f64, f64) {
        let (dx, dy) = (p[0] - x, p[1] - y);
        (dx * cos + dy * sin, -dx * sin + dy * cos)
    };
    // View rectangle grown by the half-width: segments whose box misses it cannot touch it.
    let (f_lo, f_hi) = (-view.behind_m - hw, view.ahead_m + hw);
    let (l_lo, l_hi) = (-half_span - hw, half_span + hw);

    let mut a = to_car(track.centre[first % n]);
    for k in 0..count {
        let i = (first + k) % n;
        let b = to_car(track.centre[(i + 1) % n]);
        let (sa, sb) = (a, b);
        a = b;
        let (fmin, fmax) = (sa.0.min(sb.0), sa.0.max(sb.0));
        let (lmin, lmax) = (sa.1.min(sb.1), sa.1.max(sb.1));
        if fmax < f_lo || fmin > f_hi || lmax < l_lo || lmin > l_hi {
            continue;
        }
        // Pixel (r, c) centre: f = ahead − (r + ½)·py, l = span/2 − (c + ½)·px.
        let r0 = ((view.ahead_m - (fmax + hw)) * inv_py - 0.5)
            .ceil()
            .max(0.0) as usize;
        let r1 = ((view.ahead_m - (fmin - hw)) * inv_py - 0.5).floor();
        let c0 = ((half_span - (lmax + hw)) * inv_px - 0.5).ceil().max(0.0) as usize;
        let c1 = ((half_span - (lmin - hw)) * inv_px - 0.5).floor();
        if r1 < 0.0 || c1 < 0.0 {
            continue;
        }
        let r1 = (r1 as usize).min(h - 1);
        let c1 = (c1 as usize).min(w - 1);
        let d = (sb.0 - sa.0, sb.1 - sa.1);
        let inv_len2 = 1.0 / (d.0 * d.0 + d.1 * d.1).max(1e-12);
        for r in r0..=r1 {
            let pf = view.ahead_m - (r as f64 + 0.5) * py - sa.0;
            let row = &mut out[r * w..(r + 1) * w];
            for (c, v) in row.iter_mut().enumerate().take(c1 + 1).skip(c0) {
                if stripe2.is_none() && *v != 0.0 {
                    continue;
                }
                let pl = half_span - (c as f64 + 0.5) * px - sa.1;
                let t = ((pf * d.0 + pl * d.1) * inv_len2).clamp(0.0, 1.0);
                let (ef, el) = (pf - t * d.0, pl - t * d.1);
                let d2 = ef * ef + el * el;
                match stripe2 {
                    Some(s2) if d2 <= s2 => *v = 0.5,
                    _ if d2 <= hw2 && *v == 0.0 => *v = 1.0,
                    _ => {}
                }
            }
        }
    }
}

/// Binary PGM (P5) of an image with values in `[0, 1]`, each pixel scaled up `scale`×
/// (nearest neighbour) so a 48×48 frame is visible.
pub fn to_pgm(image: &[f32], width: usize, height: usize, scale: usize) -> Vec<u8> {
    assert_eq!(image.len(), width * height);
    let s = scale.max(1);
    let mut bytes = format!("P5\n{} {}\n255\n", width * s, height * s).into_bytes();
    for r in 0..height {
        for _ in 0..s {
            for c in 0..width {
                let v = (image[r * width + c].clamp(0.0, 1.0) * 255.0).round() as u8;
                bytes.extend(std::iter::repeat_n(v, s));
            }
        }
    }
    bytes
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::track::{TrackConfig, TrackEnv};
    use crate::envs::Env;
    use std::f64::consts::PI;

    fn pose_on_centre(track: &Track, s: f64) -> (f64, f64, f64) {
        let i = track.segment_at(s);
        let p = track.point_at(s);
        let a = track.centre[i];
        let b = track.centre[(i + 1) % track.len()];
        (p[0], p[1], (b[1] - a[1]).atan2(b[0] - a[0]))
    }

    /// World point of pixel (r, c)'s centre.
    fn pixel_world(
        view: &ViewConfig,
        x: f64,
        y: f64,
        heading: f64,
        r: usize,
        c: usize,
    ) -> [f64; 2] {
        let (px, py) = view.pixel_size();
        let f = view.ahead_m - (r as f64 + 0.5) * py;
        let l = 0.5 * view.span_m - (c as f64 + 0.5) * px;
        let (s, co) = heading.sin_cos();
        [x + f * co - l * s, y + f * s + l * co]
    }

    /// Oracle: the env's own projection over the whole loop, pixel by pixel.
    fn check_against_projection(track: &Track, x: f64, y: f64, heading: f64, view: &ViewConfig) {
        let img = render(track, x, y, heading, view);
        let n = track.len();
        let mut ambiguous = 0;
        for r in 0..view.height {
            for c in 0..view.width {
                let q = pixel_world(view, x, y, heading, r, c);
                let dist = track.project(q, 0, n).cross.abs();
                let want_road = dist <= track.half_width;
                let got = img[r * view.width + c];
                if (dist - track.half_width).abs() < 1e-9 {
                    ambiguous += 1;
                    continue;
                }
                let want = match view.centre_stripe_m {
                    Some(s) if dist <= 0.5 * s => 0.5,
                    _ if want_road => 1.0,
                    _ => 0.0,
                };
                assert_eq!(got, want, "pixel ({r}, {c}) at {q:?}, distance {dist}");
            }
        }
        assert!(ambiguous <= 2);
    }

    #[test]
    fn matches_the_envs_own_on_track_rule_at_48_and_96() {
        for seed in [0u64, 3, 11] {
            let env = TrackEnv::new(seed, None);
            let track = env.track();
            let len = track.length();
            for k in 0..6 {
                let s = len * k as f64 / 6.0;
                let (x, y, hd) = pose_on_centre(track, s);
                for (dx, dy, dh) in [(0.0, 0.0, 0.0), (1.0, -0.5, 0.4), (4.0, 3.0, 2.0)] {
                    for view in [ViewConfig::square(48), ViewConfig::square(96)] {
                        check_against_projection(track, x + dx, y + dy, hd + dh, &view);
                    }
                }
            }
            let mut striped = ViewConfig::square(96);
            striped.centre_stripe_m = Some(0.6);
            let (x, y, hd) = pose_on_centre(track, 0.3 * len);
            check_against_projection(track, x, y, hd, &striped);
            let img = render(track, x, y, hd, &striped);
            assert!(img.iter().filter(|&&v| v == 0.5).count() > 20);
        }
    }

    #[test]
    fn car_on_centre_line_sees_road_at_bottom_centre() {
        for seed in 0..10u64 {
            let mut env = TrackEnv::new(seed, None);
            for episode in 0..5 {
                env.reset(episode);
                for view in [ViewConfig::square(48), ViewConfig::square(96)] {
                    let img = env.render_view(&view);
                    let (w, h) = (view.width, view.height);
                    let (cr, cc) = view.car_pixel().expect("car in view");
                    // Bottom row centre, and the car's own pixel (both centre columns).
                    for (r, c) in [(h - 1, w / 2), (h - 1, w / 2 - 1), (cr, cc), (cr, cc - 1)] {
                        assert_eq!(
                            img[r * w + c],
                            1.0,
                            "seed {seed} ep {episode} ({r},{c}) {w}"
                        );
                    }
                    // Beside the car, beyond the road edge: off road.
                    let (px, _) = view.pixel_size();
                    let off = ((track_hw(&env) + 0.6 + 1.0) / px).ceil() as usize;
                    assert_eq!(img[cr * w + cc - off], 0.0);
                    assert_eq!(img[cr * w + cc + off], 0.0);
                }
            }
        }
    }

    fn track_hw(env: &TrackEnv) -> f64 {
        env.track().half_width
    }

    #[test]
    fn turning_the_car_90_degrees_rotates_the_image() {
        // A view centred on the car: then a 90° left turn maps pixel (r, c) of the turned
        // image to pixel (N−1−c, r) of the original, exactly.
        let n_px = 48;
        let view = ViewConfig {
            width: n_px,
            height: n_px,
            ahead_m: 14.0,
            behind_m: 14.0,
            span_m: 28.0,
            centre_stripe_m: None,
        };
        for seed in [1u64, 5] {
            let env = TrackEnv::new(seed, None);
            let track = env.track();
            for k in 0..8 {
                let (x, y, hd) = pose_on_centre(track, track.length() * k as f64 / 8.0);
                let a = render(track, x, y, hd, &view);
                let b = render(track, x, y, hd + 0.5 * PI, &view);
                let mut mismatch = 0;
                let mut differ = 0;
                for r in 0..n_px {
                    for c in 0..n_px {
                        let vb = b[r * n_px + c];
                        mismatch += usize::from(vb != a[(n_px - 1 - c) * n_px + r]);
                        differ += usize::from(vb != a[r * n_px + c]);
                    }
                }
                assert!(mismatch <= 3, "seed {seed} k {k}: {mismatch} pixels off");
                assert!(differ > 100, "the turn must change the image: {differ}");
            }
        }
        // Default view: along the road the car's row is mostly grass; turned 90° the road
        // runs across the car's row and the far centre is off road.
        let mut env = TrackEnv::new(2, None);
        env.reset(0);
        let track = env.track();
        // Straightest stretch of this track.
        let i = (0..track.len())
            .min_by(|&a, &b| {
                track.curvature[a]
                    .abs()
                    .total_cmp(&track.curvature[b].abs())
            })
            .unwrap();
        let (x, y, hd) = pose_on_centre(track, track.cum_s[i] + 0.1);
        let view = ViewConfig::square(48);
        let (cr, _) = view.car_pixel().unwrap();
        let row_road = |img: &[f32]| {
            img[cr * 48..(cr + 1) * 48]
                .iter()
                .filter(|&&v| v == 1.0)
                .count()
        };
        let along = render(track, x, y, hd, &view);
        let across = render(track, x, y, hd + 0.5 * PI, &view);
        assert!(row_road(&along) <= 10, "{}", row_road(&along));
        assert!(row_road(&across) >= 30, "{}", row_road(&across));
        // 6 m ahead, centre column.
        let (_, py) = view.pixel_size();
        let ahead6 = ((view.ahead_m - 6.0) / py).floor() as usize * 48 + 24;
        assert_eq!(along[ahead6], 1.0, "road straight ahead");
        assert_eq!(across[ahead6], 0.0, "grass straight ahead after turning");
    }

    #[test]
    fn windowed_render_matches_full_scan_along_an_expert_drive() {
        let mut env = TrackEnv::new(7, Some(300));
        env.reset(0);
        for view in [ViewConfig::square(48), ViewConfig::square(96)] {
            let window = window_for(env.track(), &view);
            let mut near = vec![0.0; view.len()];
            for _ in 0..300 {
                let full = env.render_view(&view);
                env.render_view_near_into(window, &view, &mut near);
                assert_eq!(full, near);
                let action = env.expert_action();
                env.step(&action);
            }
        }
    }

    #[test]
    fn config_shapes_and_pgm() {
        let env = TrackEnv::with_config(0, None, TrackConfig::default());
        let view = ViewConfig {
            width: 40,
            height: 30,
            ..ViewConfig::default()
        };
        let img = env.render_view(&view);
        assert_eq!(img.len(), 1200);
        assert!(img.iter().all(|&v| v == 0.0 || v == 1.0));
        let pgm = to_pgm(&img, 40, 30, 2);
        assert!(pgm.starts_with(b"P5\n80 60\n255\n"));
        assert_eq!(pgm.len(), "P5\n80 60\n255\n".len() + 80 * 60);
        // Far off the track: all grass.
        let blank = render(env.track(), 1000.0, 1000.0, 0.3, &view);
        assert!(blank.iter().all(|&v| v == 0.0));
    }
}
