//! Cumulative geodesic-error curves (`curves_svg`) and log-log timing plots (`loglog_svg`) as
//! self-contained SVG documents (hand-written: axes, ticks, grid,
//! legend, one polyline per curve). Returns the text; the caller decides where it goes.

use std::fmt::Write;

/// One curve: `percent[i]` percent of vertices have error <= `thresholds[i]`.
#[derive(Clone, Debug, PartialEq)]
pub struct CurveSeries {
    pub label: String,
    pub thresholds: Vec<f64>,
    pub percent: Vec<f64>,
}

impl CurveSeries {
    pub fn from_report(label: &str, r: &super::EvalReport) -> Self {
        CurveSeries {
            label: label.to_string(),
            thresholds: r.thresholds.clone(),
            percent: r.curve_percent.clone(),
        }
    }
}

const PALETTE: [&str; 8] = [
    "#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf",
];

/// Dash patterns, cycled with a different period from the colours so that coincident curves stay visible.
const DASHES: [&str; 3] = ["none", "8 4", "2 3"];

fn xml_escape(s: &str) -> String {
    s.chars()
        .map(|c| match c {
            '&' => "&amp;".to_string(),
            '<' => "&lt;".to_string(),
            '>' => "&gt;".to_string(),
            '"' => "&quot;".to_string(),
            '\'' => "&apos;".to_string(),
            c if (c as u32) < 0x20 && c != '\t' => " ".to_string(),
            c => c.to_string(),
        })
        .collect()
}

/// A "percentage of correspondences within geodesic error" plot: x from 0 to the largest threshold
/// (0.25 by default), y from 0 to 100 %. Non-finite points are skipped; an empty series list gives the
/// empty axes.
pub fn curves_svg(series: &[CurveSeries], title: &str) -> String {
    let (w, h) = (640.0, 440.0);
    let (left, right, top, bottom) = (70.0, 20.0, 40.0, 60.0);
    let (pw, ph) = (w - left - right, h - top - bottom);
    let x_max = series
        .iter()
        .flat_map(|s| s.thresholds.iter().copied())
        .filter(|t| t.is_finite() && *t > 0.0)
        .fold(0.0f64, f64::max);
    let x_max = if x_max > 0.0 { x_max } else { 0.25 };
    let sx = |t: f64| left + pw * (t / x_max).clamp(0.0, 1.0);
    let sy = |p: f64| top + ph * (1.0 - (p / 100.0).clamp(0.0, 1.0));

    let mut s = String::new();
    let _ = writeln!(s, r#"<?xml version="1.0" encoding="UTF-8"?>"#);
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="Helvetica, Arial, sans-serif">"#
    );
    let _ = writeln!(s, r#"<rect width="{w}" height="{h}" fill="white"/>"#);
    // title centred on the page, font shrunk to fit (about 0.55 em per character)
    let title_size = (16.0f64).min((w - 20.0) / (0.55 * title.chars().count().max(1) as f64));
    let _ = writeln!(
        s,
        r#"<text x="{}" y="24" font-size="{:.1}" text-anchor="middle">{}</text>"#,
        w / 2.0,
        title_size,
        xml_escape(title)
    );
    // grid and ticks: x every x_max/5, y every 20 %
    for i in 0..=5 {
        let t = x_max * i as f64 / 5.0;
        let x = sx(t);
        let _ = writeln!(
            s,
            r##"<line x1="{x:.2}" y1="{top}" x2="{x:.2}" y2="{:.2}" stroke="#e0e0e0"/>"##,
            top + ph
        );
        let _ = writeln!(
            s,
            r#"<line x1="{x:.2}" y1="{:.2}" x2="{x:.2}" y2="{:.2}" stroke="black"/>"#,
            top + ph,
            top + ph + 5.0
        );
        let _ = writeln!(
            s,
            r#"<text x="{x:.2}" y="{:.2}" font-size="12" text-anchor="middle">{}</text>"#,
            top + ph + 20.0,
            fmt_tick(t)
        );
    }
    for i in 0..=5 {
        let p = 20.0 * i as f64;
        let y = sy(p);
        let _ = writeln!(
            s,
            r##"<line x1="{left}" y1="{y:.2}" x2="{:.2}" y2="{y:.2}" stroke="#e0e0e0"/>"##,
            left + pw
        );
        let _ = writeln!(
            s,
            r#"<line x1="{:.2}" y1="{y:.2}" x2="{left}" y2="{y:.2}" stroke="black"/>"#,
            left - 5.0
        );
        let _ = writeln!(
            s,
            r#"<text x="{:.2}" y="{:.2}" font-size="12" text-anchor="end">{p}</text>"#,
            left - 8.0,
            y + 4.0
        );
    }
    // axes
    let _ = writeln!(
        s,
        r#"<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="none" stroke="black"/>"#
    );
    let _ = writeln!(
        s,
        r#"<text x="{:.2}" y="{:.2}" font-size="13" text-anchor="middle">geodesic error (fraction of sqrt(area))</text>"#,
        left + pw / 2.0,
        h - 15.0
    );
    let _ = writeln!(
        s,
        r#"<text x="18" y="{:.2}" font-size="13" text-anchor="middle" transform="rotate(-90 18 {:.2})">% correspondences</text>"#,
        top + ph / 2.0,
        top + ph / 2.0
    );
    // curves
    for (i, c) in series.iter().enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        let pts: Vec<String> = c
            .thresholds
            .iter()
            .zip(&c.percent)
            .filter(|(t, p)| t.is_finite() && p.is_finite())
            .map(|(&t, &p)| format!("{:.2},{:.2}", sx(t), sy(p)))
            .collect();
        if !pts.is_empty() {
            let _ = writeln!(
                s,
                r#"<polyline fill="none" stroke="{color}" stroke-width="2" stroke-dasharray="{}" points="{}"/>"#,
                DASHES[(i / 2) % DASHES.len()],
                pts.join(" ")
            );
        }
    }
    // legend, lower right (the curves rise to the upper left)
    let labels: Vec<&str> = series.iter().map(|c| c.label.as_str()).collect();
    let (lw, lh) = legend_size(&labels, pw);
    let entries: Vec<(&str, &str)> = series
        .iter()
        .enumerate()
        .map(|(i, c)| (c.label.as_str(), DASHES[(i / 2) % DASHES.len()]))
        .collect();
    legend(
        &mut s,
        &entries,
        left + pw - lw - 10.0,
        top + ph - lh - 10.0,
        lw,
        lh,
    );
    s.push_str("</svg>\n");
    s
}

/// One series of a log-log plot: `y[i]` at `x[i]` (points with a non-positive or non-finite coordinate
/// are skipped).
#[derive(Clone, Debug, PartialEq)]
pub struct XySeries {
    pub label: String,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    /// Draw dashed (e.g. for extrapolated values).
    pub dashed: bool,
}

/// The legend box's width and height for `labels` (about 6.7 px per character at font size 12), at
/// most `pw - 20` wide.
fn legend_size(labels: &[&str], pw: f64) -> (f64, f64) {
    let longest = labels.iter().map(|l| l.chars().count()).max().unwrap_or(0) as f64;
    (
        (48.0 + 6.7 * longest).min(pw - 20.0),
        10.0 + 20.0 * labels.len() as f64,
    )
}

/// A legend box at (`lx`, `ly`), `lw` x `lh`: each entry's label beside a line in its palette colour
/// and dash pattern. Nothing for no entries.
fn legend(s: &mut String, entries: &[(&str, &str)], lx: f64, ly: f64, lw: f64, lh: f64) {
    if entries.is_empty() {
        return;
    }
    let _ = writeln!(
        s,
        r#"<rect x="{lx:.2}" y="{ly:.2}" width="{lw}" height="{lh}" fill="white" stroke="gray"/>"#
    );
    for (i, (label, dash)) in entries.iter().enumerate() {
        let y = ly + 18.0 + 20.0 * i as f64;
        let color = PALETTE[i % PALETTE.len()];
        let _ = writeln!(
            s,
            r#"<line x1="{:.2}" y1="{:.2}" x2="{:.2}" y2="{:.2}" stroke="{color}" stroke-width="3" stroke-dasharray="{dash}"/>"#,
            lx + 8.0,
            y - 4.0,
            lx + 32.0,
            y - 4.0
        );
        let _ = writeln!(
            s,
            r#"<text x="{:.2}" y="{y:.2}" font-size="12">{}</text>"#,
            lx + 40.0,
            xml_escape(label)
        );
    }
}

/// A log-log line plot (timings against mesh size), with decade grid lines, markers at the points and
/// a legend in the upper left.
pub fn loglog_svg(series: &[XySeries], title: &str, x_label: &str, y_label: &str) -> String {
    let (w, h) = (640.0, 440.0);
    let (left, right, top, bottom) = (70.0, 20.0, 40.0, 60.0);
    let (pw, ph) = (w - left - right, h - top - bottom);
    let pts = |c: &XySeries| -> Vec<(f64, f64)> {
        c.x.iter()
            .zip(&c.y)
            .filter(|(x, y)| x.is_finite() && y.is_finite() && **x > 0.0 && **y > 0.0)
            .map(|(&x, &y)| (x, y))
            .collect()
    };
    let all: Vec<(f64, f64)> = series.iter().flat_map(pts).collect();
    let range = |v: Vec<f64>| -> (f64, f64) {
        let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if lo.is_finite() && hi.is_finite() {
            (
                lo.log10().floor(),
                hi.log10().ceil().max(lo.log10().floor() + 1.0),
            )
        } else {
            (0.0, 1.0)
        }
    };
    let (x0, x1) = range(all.iter().map(|p| p.0).collect());
    let (y0, y1) = range(all.iter().map(|p| p.1).collect());
    let sx = |x: f64| left + pw * (x.log10() - x0) / (x1 - x0);
    let sy = |y: f64| top + ph * (1.0 - (y.log10() - y0) / (y1 - y0));
    let mut s = String::new();
    let _ = writeln!(s, r#"<?xml version="1.0" encoding="UTF-8"?>"#);
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="Helvetica, Arial, sans-serif">"#
    );
    let _ = writeln!(s, r#"<rect width="{w}" height="{h}" fill="white"/>"#);
    let title_size = (16.0f64).min((w - 20.0) / (0.55 * title.chars().count().max(1) as f64));
    let _ = writeln!(
        s,
        r#"<text x="{}" y="24" font-size="{:.1}" text-anchor="middle">{}</text>"#,
        w / 2.0,
        title_size,
        xml_escape(title)
    );
    for e in x0 as i32..=x1 as i32 {
        let x = sx(10f64.powi(e));
        let _ = writeln!(
            s,
            r##"<line x1="{x:.2}" y1="{top}" x2="{x:.2}" y2="{:.2}" stroke="#e0e0e0"/>"##,
            top + ph
        );
        let _ = writeln!(
            s,
            r#"<text x="{x:.2}" y="{:.2}" font-size="12" text-anchor="middle">1e{e}</text>"#,
            top + ph + 20.0
        );
    }
    for e in y0 as i32..=y1 as i32 {
        let y = sy(10f64.powi(e));
        let _ = writeln!(
            s,
            r##"<line x1="{left}" y1="{y:.2}" x2="{:.2}" y2="{y:.2}" stroke="#e0e0e0"/>"##,
            left + pw
        );
        let _ = writeln!(
            s,
            r#"<text x="{:.2}" y="{:.2}" font-size="12" text-anchor="end">1e{e}</text>"#,
            left - 8.0,
            y + 4.0
        );
    }
    let _ = writeln!(
        s,
        r#"<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="none" stroke="black"/>"#
    );
    let _ = writeln!(
        s,
        r#"<text x="{:.2}" y="{:.2}" font-size="13" text-anchor="middle">{}</text>"#,
        left + pw / 2.0,
        h - 15.0,
        xml_escape(x_label)
    );
    let _ = writeln!(
        s,
        r#"<text x="18" y="{:.2}" font-size="13" text-anchor="middle" transform="rotate(-90 18 {:.2})">{}</text>"#,
        top + ph / 2.0,
        top + ph / 2.0,
        xml_escape(y_label)
    );
    for (i, c) in series.iter().enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        let p = pts(c);
        if p.is_empty() {
            continue;
        }
        let line: Vec<String> = p
            .iter()
            .map(|&(x, y)| format!("{:.2},{:.2}", sx(x), sy(y)))
            .collect();
        let dash = if c.dashed { "8 4" } else { "none" };
        let _ = writeln!(
            s,
            r#"<polyline fill="none" stroke="{color}" stroke-width="2" stroke-dasharray="{dash}" points="{}"/>"#,
            line.join(" ")
        );
        for &(x, y) in &p {
            let _ = writeln!(
                s,
                r#"<circle cx="{:.2}" cy="{:.2}" r="3" fill="{color}"/>"#,
                sx(x),
                sy(y)
            );
        }
    }
    // legend, upper left
    let labels: Vec<&str> = series.iter().map(|c| c.label.as_str()).collect();
    let (lw, lh) = legend_size(&labels, pw);
    let entries: Vec<(&str, &str)> = series
        .iter()
        .map(|c| (c.label.as_str(), if c.dashed { "8 4" } else { "none" }))
        .collect();
    legend(&mut s, &entries, left + 10.0, top + 10.0, lw, lh);
    s.push_str("</svg>\n");
    s
}

fn fmt_tick(t: f64) -> String {
    let s = format!("{t:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s.is_empty() {
        "0".into()
    } else {
        s.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn svg_has_axes_legend_and_one_polyline_per_curve() {
        let t = super::super::default_thresholds(101);
        let a = CurveSeries {
            label: "ZoomOut <k=150>".into(),
            thresholds: t.clone(),
            percent: t.iter().map(|x| 100.0 * (x / 0.05).min(1.0)).collect(),
        };
        let b = CurveSeries {
            label: "nearest neighbour & co".into(),
            thresholds: t.clone(),
            percent: t.iter().map(|x| 100.0 * (x / 0.2).min(1.0)).collect(),
        };
        let svg = curves_svg(&[a, b], "test");
        assert_eq!(svg.matches("<polyline").count(), 2);
        assert!(svg.contains("ZoomOut &lt;k=150&gt;") && svg.contains("&amp; co"));
        assert!(svg.contains(">0.25<") && svg.contains(">100<"));
        assert!(svg.trim_end().ends_with("</svg>"));
        // the first point of curve a is at (left, bottom), its last at (right, top)
        assert!(svg.contains("70.00,380.00") && svg.contains("620.00,40.00"));
        let empty = curves_svg(&[], "none");
        assert_eq!(empty.matches("<polyline").count(), 0);
    }
    #[test]
    fn loglog_plot_places_decades_and_points() {
        let a = XySeries {
            label: "heat kernel".into(),
            x: vec![100.0, 1000.0, 10000.0],
            y: vec![0.01, 0.1, 1.0],
            dashed: false,
        };
        let b = XySeries {
            label: "geodesics <extrapolated>".into(),
            x: vec![100.0, 10000.0, -1.0],
            y: vec![0.1, 100.0, 5.0],
            dashed: true,
        };
        let svg = loglog_svg(&[a, b], "t", "vertices", "seconds");
        assert_eq!(svg.matches("<polyline").count(), 2);
        // 2 + 3 valid points; the negative x is skipped
        assert_eq!(svg.matches("<circle").count(), 5);
        assert!(svg.contains(">1e2<") && svg.contains(">1e4<") && svg.contains(">1e-2<"));
        assert!(svg.contains("&lt;extrapolated&gt;") && svg.contains("8 4"));
        // x 1e2..1e4 and y 1e-2..1e2: (100, 0.01) is the lower left corner, (1e4, 100) upper right
        assert!(svg.contains("70.00,380.00") && svg.contains("620.00,40.00"));
        assert_eq!(
            loglog_svg(&[], "e", "x", "y").matches("<polyline").count(),
            0
        );
    }
}
