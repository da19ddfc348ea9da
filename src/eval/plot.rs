//! Cumulative geodesic-error curves as a self-contained SVG document (hand-written: axes, ticks, grid,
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
    let _ = writeln!(
        s,
        r#"<text x="{}" y="24" font-size="16" text-anchor="middle">{}</text>"#,
        left + pw / 2.0,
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
                r#"<polyline fill="none" stroke="{color}" stroke-width="2" points="{}"/>"#,
                pts.join(" ")
            );
        }
    }
    // legend, lower right (the curves rise to the upper left)
    let n = series.len() as f64;
    let (lw, lh) = (220.0, 10.0 + 20.0 * n);
    let (lx, ly) = (left + pw - lw - 10.0, top + ph - lh - 10.0);
    if !series.is_empty() {
        let _ = writeln!(
            s,
            r#"<rect x="{lx:.2}" y="{ly:.2}" width="{lw}" height="{lh}" fill="white" stroke="gray"/>"#
        );
        for (i, c) in series.iter().enumerate() {
            let y = ly + 18.0 + 20.0 * i as f64;
            let color = PALETTE[i % PALETTE.len()];
            let _ = writeln!(
                s,
                r#"<line x1="{:.2}" y1="{:.2}" x2="{:.2}" y2="{:.2}" stroke="{color}" stroke-width="3"/>"#,
                lx + 8.0,
                y - 4.0,
                lx + 32.0,
                y - 4.0
            );
            let _ = writeln!(
                s,
                r#"<text x="{:.2}" y="{y:.2}" font-size="12">{}</text>"#,
                lx + 40.0,
                xml_escape(&c.label)
            );
        }
    }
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
}
