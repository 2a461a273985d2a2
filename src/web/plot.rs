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
