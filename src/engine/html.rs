//! Report pages every domain shares: one colour per model across a report (`Palette`), the
//! legend in its own column, line charts, minimal markdown → HTML, and the page around them.

use anyhow::Result;
use plotters::prelude::*;

const COLOURS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

pub fn colour(i: usize) -> RGBColor {
    COLOURS[i % COLOURS.len()]
}

/// One colour per model across every chart of a report: a domain lists its models once, and a
/// series named after a model (or `<model>_…`) takes that model's colour.
pub struct Palette(Vec<String>);

impl Palette {
    pub fn new(models: &[&str]) -> Self {
        Self(models.iter().map(|m| m.to_string()).collect())
    }

    pub fn of(&self, series: &str) -> RGBColor {
        let hit = self
            .0
            .iter()
            .enumerate()
            .filter(|(_, m)| series == m.as_str() || series.starts_with(&format!("{m}_")))
            .max_by_key(|(_, m)| m.len());
        colour(hit.map_or(self.0.len(), |(i, _)| i))
    }
}

/// Room a chart leaves on its right for the legend, which sits there instead of over curves.
pub const LEGEND_W: u32 = 180;

/// A legend entry's mark.
#[derive(Clone, Copy)]
pub enum Mark {
    Line(RGBColor),
    Dot(RGBColor),
    Cross(RGBColor),
    Triangle(RGBColor),
}

/// The legend in its own column right of the chart (`root.split_horizontally(width − LEGEND_W)`),
/// so it never covers a curve; plotters' own series labels are confined to the plotting area.
pub fn side_legend(area: &DrawingArea<SVGBackend, plotters::coord::Shift>, entries: &[(String, Mark)], font: u32) -> Result<()> {
    if entries.is_empty() {
        return Ok(());
    }
    let (w, _) = area.dim_in_pixel();
    let (x0, y0, row) = (4i32, 40i32, font as i32 + 7);
    let frame = [(x0, y0), (w as i32 - 6, y0 + 8 + row * entries.len() as i32)];
    area.draw(&Rectangle::new(frame, WHITE.mix(0.8).filled())).map_err(err)?;
    area.draw(&Rectangle::new(frame, BLACK)).map_err(err)?;
    for (i, (name, mark)) in entries.iter().enumerate() {
        let y = y0 + 4 + row * i as i32 + row / 2;
        match *mark {
            Mark::Line(c) => area.draw(&PathElement::new(vec![(x0 + 6, y), (x0 + 24, y)], c.stroke_width(2))),
            Mark::Dot(c) => area.draw(&Circle::new((x0 + 15, y), 3, c.filled())),
            Mark::Cross(c) => area.draw(&Cross::new((x0 + 15, y), 4, c.stroke_width(2))),
            Mark::Triangle(c) => area.draw(&TriangleMarker::new((x0 + 15, y), 5, c.filled())),
        }
        .map_err(err)?;
        area.draw(&Text::new(name.clone(), (x0 + 30, y - font as i32 / 2 - 1), ("sans-serif", font))).map_err(err)?;
    }
    Ok(())
}

pub fn err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("drawing a chart: {e}")
}

/// A line chart of named series (x, y), one colour per series in the order given.
pub fn line_chart(
    title: &str,
    x_desc: &str,
    y_desc: &str,
    series: &[(String, Vec<(f64, f64)>)],
    log_x: bool,
    palette: &Palette,
) -> Result<String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (560 + LEGEND_W, 380)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (plot, side) = root.split_horizontally(560);
        let pts = || series.iter().flat_map(|(_, p)| p.iter().copied());
        let (xmin, xmax) = pts().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), (x, _)| (a.min(x), b.max(x)));
        let ymax = pts().fold(1e-9_f64, |a, (_, y)| a.max(y)) * 1.1;
        let (xmin, xmax) = if xmin.is_finite() { (xmin, xmax.max(xmin + 1e-9)) } else { (0.0, 1.0) };
        let tx = |x: f64| if log_x { x.max(1e-9).log10() } else { x };
        let mut chart = ChartBuilder::on(&plot)
            .caption(title, ("sans-serif", 16))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(tx(xmin)..tx(xmax), 0.0..ymax)
            .map_err(err)?;
        let fmt = |v: &f64| if log_x { format!("{:.0}", 10f64.powf(*v)) } else { format!("{v:.0}") };
        chart.configure_mesh().x_desc(x_desc).y_desc(y_desc).x_label_formatter(&fmt).draw().map_err(err)?;
        for (name, p) in series {
            let col = palette.of(name);
            let p: Vec<(f64, f64)> = p.iter().map(|&(x, y)| (tx(x), y)).collect();
            chart.draw_series(LineSeries::new(p.clone(), col.stroke_width(2))).map_err(err)?;
            chart.draw_series(p.iter().map(|&q| Circle::new(q, 3, col.filled()))).map_err(err)?;
        }
        let entries: Vec<(String, Mark)> = series.iter().map(|(n, _)| (n.clone(), Mark::Line(palette.of(n)))).collect();
        side_legend(&side, &entries, 12)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// (x min, x max, y min, y max) of the first two coordinates of points.
pub fn bounds<'a, const N: usize>(points: impl Iterator<Item = &'a [f64; N]>) -> (f64, f64, f64, f64) {
    points.fold((f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY), |(x0, x1, y0, y1), p| {
        (x0.min(p[0]), x1.max(p[0]), y0.min(p[1]), y1.max(p[1]))
    })
}

/// Minimal markdown → HTML for the report's own text: headings, tables, paragraphs, lists.
pub fn md_to_html(md: &str) -> String {
    let esc = |s: &str| s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;");
    let code = |s: &str| {
        let parts: Vec<&str> = s.split('`').collect();
        let strong = |t: String| {
            t.split("**")
                .enumerate()
                .map(|(i, p)| if i % 2 == 1 { format!("<strong>{p}</strong>") } else { p.to_string() })
                .collect::<String>()
        };
        parts
            .iter()
            .enumerate()
            .map(|(i, p)| if i % 2 == 1 { format!("<code>{}</code>", esc(p)) } else { strong(esc(p)) })
            .collect::<String>()
    };
    let mut out = String::new();
    let mut in_table = false;
    for line in md.lines() {
        let l = line.trim();
        if l.starts_with('|') {
            let cells: Vec<&str> = l.trim_matches('|').split('|').map(str::trim).collect();
            if cells.iter().all(|c| c.chars().all(|ch| ch == '-')) {
                continue;
            }
            if !in_table {
                out.push_str("<table><tr>");
                for c in &cells {
                    out.push_str(&format!("<th>{}</th>", code(c)));
                }
                out.push_str("</tr>\n");
                in_table = true;
            } else {
                out.push_str("<tr>");
                for c in &cells {
                    out.push_str(&format!("<td>{}</td>", code(c)));
                }
                out.push_str("</tr>\n");
            }
            continue;
        }
        if in_table {
            out.push_str("</table>\n");
            in_table = false;
        }
        if let Some(h) = l.strip_prefix("### ") {
            out.push_str(&format!("<h3>{}</h3>\n", code(h)));
        } else if let Some(h) = l.strip_prefix("## ") {
            out.push_str(&format!("<h2>{}</h2>\n", code(h)));
        } else if let Some(h) = l.strip_prefix("# ") {
            out.push_str(&format!("<h1>{}</h1>\n", code(h)));
        } else if let Some(item) = l.strip_prefix("- ") {
            out.push_str(&format!("<li>{}</li>\n", code(item)));
        } else if !l.is_empty() {
            out.push_str(&format!("<p>{}</p>\n", code(l)));
        }
    }
    if in_table {
        out.push_str("</table>\n");
    }
    out
}

/// A whole report page: the markdown report as HTML, then the charts' `body`. The window title
/// is the report's first heading (run id and data), `kind` when it has none.
pub fn page(kind: &str, md: &str, body: &str) -> String {
    page_with_charts_before(kind, md, body, None)
}

/// [`page`] with the charts placed before the first markdown line that starts with `heading`
/// (after everything when there is none, or no such line).
pub fn page_with_charts_before(kind: &str, md: &str, body: &str, heading: Option<&str>) -> String {
    let title = md.lines().next().and_then(|l| l.strip_prefix("# ")).map_or(kind.to_string(), |h| h.replace('`', ""));
    let title = title.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;");
    let cut = heading.and_then(|h| if md.starts_with(h) { Some(0) } else { md.find(&format!("\n{h}")).map(|i| i + 1) });
    let (before, after) = md.split_at(cut.unwrap_or(md.len()));
    let after = if after.is_empty() { String::new() } else { format!("{}\n", md_to_html(after)) };
    format!(
        "<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{title}</title>\n<style>body{{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em}}table{{border-collapse:collapse;margin:1em 0;font-size:13px}}td,th{{border:1px solid #ccc;padding:3px 6px;text-align:right}}th{{background:#f4f4f4}}.maps svg{{margin:4px}}</style></head>\n<body>\n{}\n{body}\n{after}</body></html>\n",
        md_to_html(before)
    )
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_model_keeps_its_colour_whatever_the_series_order() {
        let p = super::Palette::new(&["constant_velocity", "tcfm", "tcfm_x", "ddpm"]);
        assert_eq!(p.of("ddpm"), super::colour(3));
        assert_eq!(p.of("tcfm_steps_study"), p.of("tcfm"), "a model's study series takes the model's colour");
        assert_eq!(p.of("tcfm_x_steps_study"), super::colour(2), "the longest model name that prefixes the series wins");
        assert_eq!(p.of("truth"), super::colour(4), "an unknown series takes the next free colour");
        assert_ne!(p.of("constant_velocity"), p.of("tcfm"));
    }

    #[test]
    fn the_window_title_is_the_reports_heading() {
        let html = super::page("Forecast report", "# Forecast report `id`: OpenSky a&b <c>\n\ntext\n", "");
        assert!(html.contains("<title>Forecast report id: OpenSky a&amp;b &lt;c&gt;</title>"), "{html}");
        assert!(super::page("Planning report", "no heading\n", "").contains("<title>Planning report</title>"));
    }

    #[test]
    fn report_markdown_keeps_emphasis_and_code() {
        let html = super::md_to_html("## Findings\n\n- T-CFM **beats** it, **not** on `alt` <x>\n");
        assert!(html.contains("<strong>beats</strong>") && html.contains("<strong>not</strong>"), "{html}");
        assert!(html.contains("<code>alt</code>") && html.contains("&lt;x&gt;") && !html.contains("**"), "{html}");
    }
}
