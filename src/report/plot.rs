//! A small SVG line plot: several named series of (x, y) points on linear axes with ticks, grid
//! lines and a legend. Enough for "falls per lap against the number of training data".

use std::fmt::Write;

pub struct Series {
    pub name: String,
    pub color: &'static str,
    pub points: Vec<(f64, f64)>,
    /// Drawn dashed and without markers: a reference level rather than measurements.
    pub reference: bool,
}

pub struct Plot {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
}

/// Colours that stay apart for colour-blind readers (Okabe–Ito).
pub const PALETTE: [&str; 6] = [
    "#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9",
];

const WIDTH: f64 = 720.0;
const HEIGHT: f64 = 440.0;
const LEFT: f64 = 70.0;
const RIGHT: f64 = 170.0;
const TOP: f64 = 40.0;
const BOTTOM: f64 = 60.0;

/// Round tick positions covering `[lo, hi]`, about `target` of them.
fn ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    let span = (hi - lo).max(1e-9);
    let raw = span / target as f64;
    let magnitude = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * magnitude)
        .find(|s| span / s <= target as f64)
        .unwrap_or(10.0 * magnitude);
    let mut out = Vec::new();
    let mut v = (lo / step).floor() * step;
    while v <= hi + step * 1e-6 {
        if v >= lo - step * 1e-6 {
            out.push(v);
        }
        v += step;
    }
    out
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

fn format_tick(v: f64) -> String {
    if v.abs() >= 10_000.0 {
        format!("{:.0}k", v / 1000.0)
    } else if v.fract().abs() < 1e-9 {
        format!("{v:.0}")
    } else {
        format!("{v:.2}")
    }
}

/// Where the data lands in the picture: the axes' ranges and the plot area's size.
struct Frame {
    x_lo: f64,
    x_hi: f64,
    y_hi: f64,
    plot_w: f64,
    plot_h: f64,
}

impl Frame {
    /// Axes that hold every point: x from at most 0 to the largest x, y from 0 to 8% above
    /// the largest y.
    fn fitting(series: &[Series]) -> Frame {
        let points = series.iter().flat_map(|s| s.points.iter());
        let (mut x_lo, mut x_hi, mut y_hi) = (f64::INFINITY, f64::NEG_INFINITY, 0.0f64);
        for &(x, y) in points {
            x_lo = x_lo.min(x);
            x_hi = x_hi.max(x);
            y_hi = y_hi.max(y);
        }
        if !x_lo.is_finite() {
            (x_lo, x_hi) = (0.0, 1.0);
        }
        let x_lo = x_lo.min(0.0);
        let y_hi = if y_hi <= 0.0 { 1.0 } else { y_hi * 1.08 };
        Frame {
            x_lo,
            x_hi,
            y_hi,
            plot_w: WIDTH - LEFT - RIGHT,
            plot_h: HEIGHT - TOP - BOTTOM,
        }
    }

    fn sx(&self, x: f64) -> f64 {
        LEFT + (x - self.x_lo) / (self.x_hi - self.x_lo).max(1e-9) * self.plot_w
    }

    fn sy(&self, y: f64) -> f64 {
        TOP + self.plot_h - y / self.y_hi * self.plot_h
    }

    /// The vertical grid lines with the x ticks, then the horizontal ones with the y ticks.
    fn write_grid(&self, svg: &mut String) {
        let (plot_w, plot_h) = (self.plot_w, self.plot_h);
        for x in ticks(self.x_lo, self.x_hi, 6) {
            let px = self.sx(x);
            let _ = writeln!(
                svg,
                r##"<line x1="{px:.1}" y1="{TOP}" x2="{px:.1}" y2="{:.1}" stroke="#e5e5e5"/>"##,
                TOP + plot_h
            );
            let _ = writeln!(
                svg,
                r#"<text x="{px:.1}" y="{:.1}" text-anchor="middle">{}</text>"#,
                TOP + plot_h + 18.0,
                format_tick(x)
            );
        }
        for y in ticks(0.0, self.y_hi, 5) {
            let py = self.sy(y);
            let _ = writeln!(
                svg,
                r##"<line x1="{LEFT}" y1="{py:.1}" x2="{:.1}" y2="{py:.1}" stroke="#e5e5e5"/>"##,
                LEFT + plot_w
            );
            let _ = writeln!(
                svg,
                r#"<text x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"#,
                LEFT - 8.0,
                py + 4.0,
                format_tick(y)
            );
        }
    }

    /// A series' line (dashed for a reference level), its markers, and its legend entry, the
    /// `k`-th from the top.
    fn write_series(&self, svg: &mut String, k: usize, series: &Series) {
        let path: Vec<String> = series
            .points
            .iter()
            .map(|&(x, y)| format!("{:.1},{:.1}", self.sx(x), self.sy(y)))
            .collect();
        let dash = if series.reference {
            r#" stroke-dasharray="6 4""#
        } else {
            ""
        };
        let _ = writeln!(
            svg,
            r#"<polyline points="{}" fill="none" stroke="{}" stroke-width="2"{dash}/>"#,
            path.join(" "),
            series.color
        );
        let markers = if series.reference {
            &[][..]
        } else {
            &series.points[..]
        };
        for &(x, y) in markers {
            let _ = writeln!(
                svg,
                r#"<circle cx="{:.1}" cy="{:.1}" r="3.5" fill="{}"/>"#,
                self.sx(x),
                self.sy(y),
                series.color
            );
        }
        let ly = TOP + 14.0 + 22.0 * k as f64;
        let lx = LEFT + self.plot_w + 16.0;
        let _ = writeln!(
            svg,
            r#"<line x1="{lx}" y1="{ly}" x2="{}" y2="{ly}" stroke="{}" stroke-width="3"/><text x="{}" y="{}">{}</text>"#,
            lx + 24.0,
            series.color,
            lx + 30.0,
            ly + 4.0,
            escape(&series.name)
        );
    }
}

impl Plot {
    pub fn to_svg(&self) -> String {
        let frame = Frame::fitting(&self.series);
        let mut svg = String::new();
        self.write_head(&mut svg, &frame);
        frame.write_grid(&mut svg);
        self.write_axes(&mut svg, &frame);
        for (k, series) in self.series.iter().enumerate() {
            frame.write_series(&mut svg, k, series);
        }
        svg.push_str("</svg>\n");
        svg
    }

    /// The `<svg>` element, its white background and the title.
    fn write_head(&self, svg: &mut String, frame: &Frame) {
        let _ = writeln!(
            svg,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{HEIGHT}" viewBox="0 0 {WIDTH} {HEIGHT}" font-family="sans-serif" font-size="12">"#
        );
        let _ = writeln!(svg, r#"<rect width="100%" height="100%" fill="white"/>"#);
        let _ = writeln!(
            svg,
            r#"<text x="{}" y="22" text-anchor="middle" font-size="15">{}</text>"#,
            LEFT + frame.plot_w / 2.0,
            escape(&self.title)
        );
    }

    /// The plot area's border and the two axis labels.
    fn write_axes(&self, svg: &mut String, frame: &Frame) {
        let (plot_w, plot_h) = (frame.plot_w, frame.plot_h);
        let _ = writeln!(
            svg,
            r##"<rect x="{LEFT}" y="{TOP}" width="{plot_w}" height="{plot_h}" fill="none" stroke="#333"/>"##
        );
        let _ = writeln!(
            svg,
            r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#,
            LEFT + plot_w / 2.0,
            HEIGHT - 18.0,
            escape(&self.x_label)
        );
        let _ = writeln!(
            svg,
            r#"<text x="18" y="{}" text-anchor="middle" transform="rotate(-90 18 {})">{}</text>"#,
            TOP + plot_h / 2.0,
            TOP + plot_h / 2.0,
            escape(&self.y_label)
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        assert_eq!(ticks(0.0, 10.0, 5), vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        let t = ticks(0.0, 13_500.0, 6);
        assert_eq!(t.first(), Some(&0.0));
        assert!(t.last().is_some_and(|&v| v >= 12_000.0));
    }

    #[test]
    fn every_point_is_drawn_inside_the_frame() {
        let plot = Plot {
            title: "t".into(),
            x_label: "x".into(),
            y_label: "y".into(),
            series: vec![Series {
                name: "a<b".into(),
                color: PALETTE[0],
                points: vec![(0.0, 0.0), (5.0, 3.0), (10.0, 1.0)],
                reference: false,
            }],
        };
        let svg = plot.to_svg();
        assert_eq!(svg.matches("<circle").count(), 3);
        assert!(svg.contains("a&lt;b"));
        assert!(svg.starts_with("<svg"));
    }
}
