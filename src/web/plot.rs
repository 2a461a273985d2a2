//! Line charts as inline SVG, rendered on the server. Hand-written because the dashboard
//! needs one kind of chart (a few series over an index, linear or log axis) and a plotting
//! crate would add its font and backend stack to the build for it.

use maud::{Markup, PreEscaped, html};

/// One line of a chart.
pub struct Series<'a> {
    pub name: &'a str,
    pub points: Vec<(f64, f64)>,
    /// CSS colour.
    pub colour: &'a str,
}

const W: f64 = 640.0;
const H: f64 = 260.0;
const LEFT: f64 = 64.0;
const RIGHT: f64 = 12.0;
const TOP: f64 = 24.0;
const BOTTOM: f64 = 36.0;

/// A chart of `series` with `x_label` and `y_label`; a `log` y axis plots positive values
/// only. Empty series draw the axes and say that there is nothing yet.
pub fn line_chart(
    title: &str,
    series: &[Series],
    x_label: &str,
    y_label: &str,
    log: bool,
) -> Markup {
    let ty = |y: f64| if log { y.max(1e-300).log10() } else { y };
    let finite: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .filter(|&(x, y)| x.is_finite() && y.is_finite() && (!log || y > 0.0))
        .map(|(x, y)| (x, ty(y)))
        .collect();
    let (x0, x1) = bounds(finite.iter().map(|p| p.0));
    let (y0, y1) = bounds(finite.iter().map(|p| p.1));
    let sx = |x: f64| LEFT + (x - x0) / (x1 - x0) * (W - LEFT - RIGHT);
    let sy = |y: f64| H - BOTTOM - (y - y0) / (y1 - y0) * (H - TOP - BOTTOM);
    let y_ticks: Vec<f64> = (0..=4).map(|i| y0 + (y1 - y0) * i as f64 / 4.0).collect();
    let label = |v: f64| {
        if log {
            format!("{:.0e}", 10f64.powf(v))
        } else if v.abs() >= 1e4 || (v != 0.0 && v.abs() < 1e-2) {
            format!("{v:.1e}")
        } else {
            format!("{v:.2}")
        }
    };
    html! {
        figure.chart {
            svg viewBox={ "0 0 " (W) " " (H) } role="img" aria-label=(title) preserveAspectRatio="xMidYMid meet" {
                title { (title) }
                line.axis x1=(LEFT) y1=(H - BOTTOM) x2=(W - RIGHT) y2=(H - BOTTOM) {}
                line.axis x1=(LEFT) y1=(TOP) x2=(LEFT) y2=(H - BOTTOM) {}
                @for t in &y_ticks {
                    line.grid x1=(LEFT) y1=(sy(*t)) x2=(W - RIGHT) y2=(sy(*t)) {}
                    text.tick x=(LEFT - 6.0) y=(sy(*t) + 4.0) text-anchor="end" { (label(*t)) }
                }
                text.tick x=(LEFT) y=(H - BOTTOM + 16.0) text-anchor="middle" { (format!("{x0:.0}")) }
                text.tick x=(W - RIGHT) y=(H - BOTTOM + 16.0) text-anchor="end" { (format!("{x1:.0}")) }
                text.axis-label x=((LEFT + W - RIGHT) / 2.0) y=(H - 4.0) text-anchor="middle" { (x_label) }
                text.axis-label x="4" y="14" { (y_label) @if log { " (log)" } }
                @for s in series {
                    polyline fill="none" stroke=(s.colour) stroke-width="2" points=(PreEscaped(
                        s.points.iter()
                            .filter(|&&(x, y)| x.is_finite() && y.is_finite() && (!log || y > 0.0))
                            .map(|&(x, y)| format!("{:.1},{:.1}", sx(x), sy(ty(y))))
                            .collect::<Vec<_>>().join(" ")
                    )) {}
                }
                @if finite.is_empty() {
                    text.tick x=(W / 2.0) y=(H / 2.0) text-anchor="middle" { "no data yet" }
                }
            }
            figcaption {
                @for s in series { span.key style={ "border-color:" (s.colour) } { (s.name) } " " }
            }
        }
    }
}

/// The range of the values, widened when empty or flat.
fn bounds(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    if !lo.is_finite() {
        (0.0, 1.0)
    } else if hi - lo < 1e-12 {
        (lo - 0.5, hi + 0.5)
    } else {
        (lo, hi)
    }
}

/// The colour of group `k` of many: hues a golden angle apart, so neighbours differ.
pub fn group_colour(k: usize) -> String {
    format!("hsl({:.0} 65% 48%)", (k as f64 * 137.508) % 360.0)
}

/// One point of a scatter.
pub struct Dot {
    pub xy: [f64; 2],
    pub group: usize,
    /// The tooltip.
    pub title: String,
    /// Drawn with a ring.
    pub flagged: bool,
}

/// Most groups named in a scatter's key.
const MAX_KEYED_GROUPS: usize = 40;

/// A scatter of `dots` coloured by group (`group_name` names them in the key), flagged ones
/// ringed; equal scales on both axes (a projection's distances are its meaning).
pub fn scatter(
    title: &str,
    dots: &[Dot],
    x_label: &str,
    y_label: &str,
    group_name: impl Fn(usize) -> String,
) -> Markup {
    let groups = dots.iter().map(|d| d.group + 1).max().unwrap_or(0);
    const SIZE: f64 = 480.0;
    const PAD: f64 = 16.0;
    let (x0, x1) = bounds(dots.iter().map(|d| d.xy[0]).filter(|v| v.is_finite()));
    let (y0, y1) = bounds(dots.iter().map(|d| d.xy[1]).filter(|v| v.is_finite()));
    let span = (x1 - x0).max(y1 - y0);
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let s = |v: f64, c: f64| SIZE / 2.0 + (v - c) / span * (SIZE - 2.0 * PAD);
    html! {
        figure.chart.scatter {
            svg viewBox={ "0 0 " (SIZE) " " (SIZE) } role="img" aria-label=(title) {
                title { (title) }
                rect.frame x="0.5" y="0.5" width=(SIZE - 1.0) height=(SIZE - 1.0) {}
                text.axis-label x=(SIZE / 2.0) y=(SIZE - 4.0) text-anchor="middle" { (x_label) }
                text.axis-label x="6" y="14" { (y_label) }
                @for d in dots.iter().filter(|d| d.xy.iter().all(|v| v.is_finite())) {
                    circle class=[d.flagged.then_some("flagged")] data-group=(d.group)
                        cx=(format!("{:.1}", s(d.xy[0], cx))) cy=(format!("{:.1}", SIZE - s(d.xy[1], cy)))
                        r="4" fill=(group_colour(d.group)) { title { (d.title) } }
                }
            }
            @if groups <= MAX_KEYED_GROUPS {
                figcaption {
                    @for g in 0..groups { span.key style={ "border-color:" (group_colour(g)) } { (group_name(g)) } " " }
                }
            }
        }
    }
}

/// A score's colour on a blue-to-yellow ramp (viridis-like stops), `t` in [0, 1].
pub fn ramp(t: f64) -> String {
    const STOPS: [[f64; 3]; 5] = [
        [68., 1., 84.],
        [59., 82., 139.],
        [33., 145., 140.],
        [94., 201., 98.],
        [253., 231., 37.],
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    } * (STOPS.len() - 1) as f64;
    let i = (t.floor() as usize).min(STOPS.len() - 2);
    let f = t - i as f64;
    let c: Vec<u8> = (0..3)
        .map(|k| (STOPS[i][k] + f * (STOPS[i + 1][k] - STOPS[i][k])).round() as u8)
        .collect();
    format!("rgb({} {} {})", c[0], c[1], c[2])
}

/// One candidate pose on the half-sphere.
pub struct Pose {
    pub theta_deg: f64,
    pub phi_deg: f64,
    pub score: f64,
    pub best: bool,
}

/// The upper half-sphere seen from above: the azimuth theta around, the elevation phi
/// inwards (the rim is phi 0, the centre the top view, phi 90), each pose coloured by its
/// score on [`ramp`] between the lowest and the highest, the best one ringed.
pub fn half_sphere(title: &str, poses: &[Pose]) -> Markup {
    const SIZE: f64 = 420.0;
    const R: f64 = 180.0;
    let c = SIZE / 2.0;
    let (lo, hi) = bounds(poses.iter().map(|p| p.score).filter(|v| v.is_finite()));
    let at = |theta: f64, phi: f64| {
        let r = R * (90.0 - phi.clamp(0.0, 90.0)) / 90.0;
        let a = theta.to_radians();
        (c + r * a.cos(), c - r * a.sin())
    };
    html! {
        figure.chart.sphere {
            svg viewBox={ "0 0 " (SIZE) " " (SIZE) } role="img" aria-label=(title) {
                title { (title) }
                @for phi in [0.0, 30.0, 60.0] {
                    circle.grid cx=(c) cy=(c) r=(R * (90.0 - phi) / 90.0) fill="none" {}
                    text.tick x=(c + 3.0) y=(c - R * (90.0 - phi) / 90.0 - 3.0) { "φ " (phi) "°" }
                }
                @for theta in (0..360).step_by(45) {
                    @let (x, y) = at(theta as f64, 0.0);
                    line.grid x1=(c) y1=(c) x2=(x) y2=(y) {}
                    @let (tx, ty) = at(theta as f64, -9.0);
                    text.tick x=(format!("{tx:.0}")) y=(format!("{:.0}", ty + 4.0)) text-anchor="middle" { (theta) "°" }
                }
                @for p in poses {
                    @let (x, y) = at(p.theta_deg, p.phi_deg);
                    circle class=[p.best.then_some("best")] data-score=(format!("{:.4}", p.score))
                        cx=(format!("{x:.1}")) cy=(format!("{y:.1}")) r=(if p.best { "8" } else { "6" })
                        fill=(ramp((p.score - lo) / (hi - lo))) {
                        title { "θ " (p.theta_deg) "°, φ " (p.phi_deg) "°: score " (format!("{:.3}", p.score)) }
                    }
                }
            }
            figcaption {
                span.ramp style={ "background: linear-gradient(to right, " (ramp(0.0)) ", " (ramp(0.5)) ", " (ramp(1.0)) ")" } {}
                " " (format!("{lo:.3}")) " to " (format!("{hi:.3}")) "; the ringed pose scores best"
            }
        }
    }
}
