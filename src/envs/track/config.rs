//! Every tunable number of the track, the car, the sensors and the expert.

/// Every tunable number of the track, the car, the sensors and the expert.
///
/// The defaults are the tuned values for which behaviour cloning shows compounding errors and
/// DAgger does not: `apprentice demo` shows the gap through the whole service.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackConfig {
    /// Mean radius `R` of the loop, m.
    pub mean_radius: f64,
    /// Largest relative amplitude of the radial wobble: harmonic `k` gets `aₖ ~ U(0, wobble/√k)`
    /// before the whole wobble is scaled so that its peak is at most this.
    pub radius_wobble: f64,
    /// Harmonics `2..=max_harmonic` shape the loop.
    pub max_harmonic: u32,
    /// Points of the closed centre-line polyline.
    pub points: usize,
    /// Half the track's width, m.
    pub half_width: f64,
    /// Bicycle wheelbase `L`, m.
    pub wheelbase: f64,
    /// Front-wheel angle at steer = ±1, rad.
    pub max_steer_angle: f64,
    /// Speed at throttle = 1, m/s.
    pub max_speed: f64,
    /// Speed at throttle = 0, m/s: the car never stops, so a learner cannot "win" by parking
    /// (it would never fall), and a slow learner still shows up as less progress.
    pub min_speed: f64,
    /// Time constant of the speed's first-order lag towards the throttle command, s.
    pub speed_time_constant: f64,
    /// Integration step, s.
    pub dt: f64,
    /// Ray directions relative to the heading, degrees (positive = left).
    pub ray_angles_deg: Vec<f64>,
    /// Length of each range-finder ray, m (a ray that hits nothing reads 1).
    pub ray_range: f64,
    /// Default steps per episode.
    pub horizon: u32,
    /// Pure-pursuit lookahead at standstill, m.
    pub lookahead_base: f64,
    /// Extra lookahead per m/s of speed, s.
    pub lookahead_per_speed: f64,
    /// Lateral acceleration the expert allows in bends, m/s²: `v = √(a_lat / κ)`.
    pub lateral_accel: f64,
    /// How far ahead the expert looks for the sharpest bend when choosing speed, m.
    pub speed_preview: f64,
    /// Largest start offset from the centre line, m (uniform on ±).
    pub start_offset: f64,
    /// Largest start heading error, rad (uniform on ±).
    pub start_heading: f64,
    /// Reward lost per fall, m of progress.
    pub fall_penalty: f64,
    /// Speed after a rescue, as a fraction of `max_speed`.
    pub rescue_speed_fraction: f64,
    /// The expert takes over when |cross-track| exceeds this fraction of the half-width ...
    pub intervene_fraction: f64,
    /// ... or the heading differs from the track's by more than this, rad.
    pub intervene_heading: f64,
}

impl Default for TrackConfig {
    fn default() -> Self {
        TrackConfig {
            mean_radius: 50.0,
            radius_wobble: 0.5,
            max_harmonic: 5,
            points: 400,
            half_width: 1.75,
            wheelbase: 2.5,
            max_steer_angle: 0.5,
            max_speed: 14.0,
            min_speed: 4.0,
            speed_time_constant: 1.0,
            dt: 0.1,
            ray_angles_deg: vec![-90.0, -50.0, -25.0, -10.0, 0.0, 10.0, 25.0, 50.0, 90.0],
            ray_range: 30.0,
            horizon: 450,
            lookahead_base: 3.0,
            lookahead_per_speed: 0.5,
            lateral_accel: 5.0,
            speed_preview: 25.0,
            start_offset: 0.5,
            start_heading: 0.05,
            fall_penalty: 20.0,
            rescue_speed_fraction: 0.2,
            intervene_fraction: 0.6,
            intervene_heading: 0.5,
        }
    }
}
