//! `mab curve`: the learning curve of a training run (`mab train`'s `log.csv`, written by
//! `mab_model::train::log_csv`) as one SVG of panels sharing the x axis (training steps):
//! the training and validation losses (log y, in units where the prior scores 1), the
//! validation RMSE of the network and of its prior in millimetres, and, where the log has
//! them, the per-layer update/weight ratios and gradient norms (log y, one line per layer).
//!
//! Older logs lack `total_steps`, `val_prior_rmse_mm` and the per-layer columns: x is then
//! the running sum of `steps`, and the panels without their columns are left out. Empty
//! fields and `NaN` are gaps in a line; values a log axis cannot show (zero, negative) too.

use clap::Args;
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::ops::Range;
use std::path::{Path, PathBuf};

#[derive(Args)]
pub struct CurveArgs {
    /// The training log (`log.csv` in the checkpoint directory of `mab train`).
    pub log: PathBuf,
    /// The SVG to write.
    #[arg(long)]
    pub out: PathBuf,
    /// The title (default: the log's path as given).
    #[arg(long)]
    pub title: Option<String>,
}

pub fn run(args: &CurveArgs) -> Result<(), String> {
    let text = std::fs::read_to_string(&args.log)
        .map_err(|e| format!("cannot read {}: {e}", args.log.display()))?;
    let log = Log::parse(&text, &args.log)?;
    let title = args
        .title
        .clone()
        .unwrap_or_else(|| args.log.display().to_string());
    let panels = log.panels();
    let svg = render(&log, &panels, &title)?;
    write_atomic(&args.out, svg.as_bytes())?;
    println!(
        "{}: {} epoch{}, {} steps; panels: {}",
        args.out.display(),
        log.rows,
        if log.rows == 1 { "" } else { "s" },
        fmt_steps(log.x.last().copied().unwrap_or(0.0)),
        panels
            .iter()
            .map(|p| p.caption.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}

// ---------------------------------------------------------------------------------------
// The log

/// The columns a log must have: x comes from `total_steps` or, failing that, `steps`.
const REQUIRED: [&str; 2] = ["train_loss", "val_loss"];
const GRAD: &str = "grad_norm:";
const RATIO: &str = "update_ratio:";

struct Log {
    names: Vec<String>,
    /// Column-major values; NaN where the field was empty or NaN.
    columns: Vec<Vec<f64>>,
    rows: usize,
    /// Training steps at the end of each row's epoch.
    x: Vec<f64>,
}

impl Log {
    fn parse(text: &str, path: &Path) -> Result<Log, String> {
        let file = path.display();
        let mut lines = text
            .lines()
            .enumerate()
            .map(|(i, l)| (i + 1, l.trim_end_matches('\r')))
            .filter(|(_, l)| !l.trim().is_empty());
        let (header_line, header) = lines
            .next()
            .ok_or_else(|| format!("{file}: empty, not a training log"))?;
        let names: Vec<String> = header.split(',').map(|s| s.trim().to_string()).collect();
        for (k, n) in names.iter().enumerate() {
            if n.is_empty() {
                return Err(format!(
                    "{file}:{header_line}: column {} of the header has no name",
                    k + 1
                ));
            }
            if names[..k].contains(n) {
                return Err(format!(
                    "{file}:{header_line}: column `{n}` appears twice in the header"
                ));
            }
        }
        let has = |c: &str| names.iter().any(|n| n == c);
        let mut missing: Vec<&str> = REQUIRED.iter().copied().filter(|c| !has(c)).collect();
        if !has("total_steps") && !has("steps") {
            missing.push("steps (or total_steps)");
        }
        if !missing.is_empty() {
            return Err(format!(
                "{file}:{header_line}: the header lacks the column{} {} (a training log from \
                 `mab train` starts `epoch,steps,total_steps,train_loss,...`)",
                if missing.len() > 1 { "s" } else { "" },
                missing.join(", ")
            ));
        }
        let mut columns = vec![Vec::new(); names.len()];
        let mut rows = 0;
        for (line, l) in lines {
            let fields: Vec<&str> = l.split(',').collect();
            if fields.len() != names.len() {
                return Err(format!(
                    "{file}:{line}: {} fields, the header has {}",
                    fields.len(),
                    names.len()
                ));
            }
            for ((f, col), name) in fields.iter().zip(&mut columns).zip(&names) {
                let f = f.trim();
                let v = if f.is_empty() {
                    f64::NAN
                } else {
                    f.parse::<f64>().map_err(|_| {
                        format!("{file}:{line}: column `{name}`: `{f}` is not a number")
                    })?
                };
                col.push(v);
            }
            rows += 1;
        }
        if rows == 0 {
            return Err(format!(
                "{file}:{header_line}: a header and no epochs, nothing to draw"
            ));
        }
        let mut log = Log {
            names,
            columns,
            rows,
            x: Vec::new(),
        };
        log.x = log.steps_axis();
        Ok(log)
    }

    fn col(&self, name: &str) -> Option<&[f64]> {
        self.names
            .iter()
            .position(|n| n == name)
            .map(|k| self.columns[k].as_slice())
    }

    /// `total_steps` where a row has it (older logs, and rows of an older history, have none
    /// or 0); elsewhere the previous x plus the row's `steps` (the last known `steps`, or 1,
    /// when that too is missing).
    fn steps_axis(&self) -> Vec<f64> {
        let total = self.col("total_steps");
        let steps = self.col("steps");
        let mut x = Vec::with_capacity(self.rows);
        let (mut prev, mut last_steps) = (0.0, 1.0);
        for i in 0..self.rows {
            if let Some(s) = steps.map(|s| s[i]).filter(|s| s.is_finite() && *s > 0.0) {
                last_steps = s;
            }
            let v = match total.map(|t| t[i]).filter(|t| t.is_finite() && *t > 0.0) {
                Some(t) => t,
                None => prev + last_steps,
            };
            x.push(v);
            prev = v;
        }
        x
    }

    /// The layers with a column under `prefix`, in the log's order.
    fn layers(&self, prefix: &str) -> Vec<(&str, &[f64])> {
        self.names
            .iter()
            .zip(&self.columns)
            .filter_map(|(n, c)| n.strip_prefix(prefix).map(|l| (l, c.as_slice())))
            .collect()
    }

    /// The row with the lowest validation loss.
    fn best(&self) -> Option<usize> {
        let v = self.col("val_loss")?;
        (0..self.rows)
            .filter(|&i| v[i].is_finite())
            .min_by(|&a, &b| v[a].total_cmp(&v[b]))
    }

    fn epoch(&self, row: usize) -> f64 {
        self.col("epoch")
            .map(|e| e[row])
            .filter(|e| e.is_finite())
            .unwrap_or((row + 1) as f64)
    }

    /// One line under the title: epochs, steps, the best validation epoch.
    fn summary(&self) -> String {
        let mut s = format!(
            "{} epoch{}, {} training steps",
            self.rows,
            if self.rows == 1 { "" } else { "s" },
            fmt_steps(self.x[self.rows - 1])
        );
        if let Some(b) = self.best() {
            let val = self.col("val_loss").map_or(f64::NAN, |v| v[b]);
            s.push_str(&format!(
                "; best validation loss {} at epoch {} (step {})",
                fmt_num(val),
                fmt_num(self.epoch(b)),
                fmt_steps(self.x[b])
            ));
            let rmse = self.col("val_rmse_mm").map_or(f64::NAN, |v| v[b]);
            if rmse.is_finite() {
                s.push_str(&format!(", RMSE {rmse:.1} mm"));
                let prior = self.col("val_prior_rmse_mm").map_or(f64::NAN, |v| v[b]);
                if prior.is_finite() && prior > 0.0 {
                    s.push_str(&format!(" (prior {prior:.1} mm)"));
                }
            }
        }
        s
    }

    fn panels(&self) -> Vec<Panel> {
        let mut panels = Vec::new();
        let col = |n: &str| self.col(n).map(<[f64]>::to_vec);
        let mut loss = Panel::new("training and validation loss", "loss (prior = 1)", true);
        for (name, label, colour) in [
            ("train_loss", "training", BLUE10),
            ("val_loss", "validation", ORANGE10),
        ] {
            if let Some(ys) = col(name) {
                loss.series
                    .push(Series::new(label, ys, colour, Dash::Solid));
            }
        }
        // The prior's own loss on the same training batches (batches differ in difficulty, so
        // progress is the gap between this and the training loss). Older logs lack it, and
        // their records read 0: not a measurement.
        if let Some(mut ys) = col("train_prior_loss") {
            ys.iter_mut()
                .filter(|v| **v <= 0.0)
                .for_each(|v| *v = f64::NAN);
            if ys.iter().any(|v| v.is_finite()) {
                loss.series.push(Series::new(
                    "prior, same training batches",
                    ys,
                    GREY,
                    Dash::Dashed,
                ));
            }
        }
        loss.reference = Some((1.0, "prior"));
        loss.best = self
            .best()
            .and_then(|b| Some((self.x[b], self.col("val_loss")?[b])));
        panels.push(loss);

        // A column without a single value is as good as missing (no validation clips).
        let col = |n: &str| col(n).filter(|ys| ys.iter().any(|v| v.is_finite()));
        if let Some(ys) = col("val_rmse_mm") {
            let mut rmse = Panel::new("validation RMSE", "RMSE (mm)", false);
            rmse.series
                .push(Series::new("network", ys, BLUE10, Dash::Solid));
            if let Some(mut prior) = col("val_prior_rmse_mm") {
                // Records from before the column was logged read 0: not a measurement.
                prior
                    .iter_mut()
                    .filter(|v| **v <= 0.0)
                    .for_each(|v| *v = f64::NAN);
                if prior.iter().any(|v| v.is_finite()) {
                    rmse.series
                        .push(Series::new("prior", prior, GREY, Dash::Dashed));
                }
            }
            panels.push(rmse);
        }

        for (prefix, caption, desc) in [
            (
                RATIO,
                "per-layer update / weight ratio",
                "|update| / |weight|",
            ),
            (GRAD, "per-layer gradient norm", "|gradient|"),
        ] {
            let mut layers = self.layers(prefix);
            layers.retain(|(_, ys)| ys.iter().any(|v| v.is_finite()));
            if layers.is_empty() {
                continue;
            }
            let mut p = Panel::new(caption, desc, true);
            p.per_layer = true;
            for (k, (l, ys)) in layers.iter().enumerate() {
                let (colour, dash) = layer_style(k);
                p.series.push(Series::new(l, ys.to_vec(), colour, dash));
            }
            panels.push(p);
        }
        panels
    }
}

// ---------------------------------------------------------------------------------------
// The panels

#[derive(Clone, Copy, PartialEq)]
enum Dash {
    Solid,
    Dashed,
    Dotted,
}

struct Series {
    name: String,
    ys: Vec<f64>,
    colour: RGBColor,
    dash: Dash,
}

impl Series {
    fn new(name: &str, ys: Vec<f64>, colour: RGBColor, dash: Dash) -> Series {
        Series {
            name: name.to_string(),
            ys,
            colour,
            dash,
        }
    }
}

struct Panel {
    caption: String,
    y_desc: String,
    log: bool,
    series: Vec<Series>,
    /// A horizontal line at this value, labelled.
    reference: Option<(f64, &'static str)>,
    /// A point to ring (the best validation epoch).
    best: Option<(f64, f64)>,
    /// One line per layer: the layer panels share one legend (same colours).
    per_layer: bool,
}

impl Panel {
    fn new(caption: &str, y_desc: &str, log: bool) -> Panel {
        Panel {
            caption: caption.to_string(),
            y_desc: y_desc.to_string(),
            log,
            series: Vec::new(),
            reference: None,
            best: None,
            per_layer: false,
        }
    }

    /// Whether the panel's axis can show `v`.
    fn shows(&self, v: f64) -> bool {
        v.is_finite() && (!self.log || v > 0.0)
    }

    /// The smallest and largest values the panel shows (the reference line's included).
    fn extent(&self) -> Option<(f64, f64)> {
        let vals = self
            .series
            .iter()
            .flat_map(|s| s.ys.iter().copied())
            .chain(self.reference.map(|r| r.0))
            .filter(|v| self.shows(*v));
        vals.fold(None, |acc, v| match acc {
            None => Some((v, v)),
            Some((lo, hi)) => Some((f64::min(lo, v), f64::max(hi, v))),
        })
    }
}

const BLUE10: RGBColor = RGBColor(0x1f, 0x77, 0xb4);
const ORANGE10: RGBColor = RGBColor(0xff, 0x7f, 0x0e);
const GREY: RGBColor = RGBColor(0x70, 0x70, 0x70);
/// Tableau's ten; past ten layers the colours repeat dashed, then dotted.
const TAB10: [RGBColor; 10] = [
    RGBColor(0x1f, 0x77, 0xb4),
    RGBColor(0xff, 0x7f, 0x0e),
    RGBColor(0x2c, 0xa0, 0x2c),
    RGBColor(0xd6, 0x27, 0x28),
    RGBColor(0x94, 0x67, 0xbd),
    RGBColor(0x8c, 0x56, 0x4b),
    RGBColor(0xe3, 0x77, 0xc2),
    RGBColor(0x7f, 0x7f, 0x7f),
    RGBColor(0xbc, 0xbd, 0x22),
    RGBColor(0x17, 0xbe, 0xcf),
];

fn layer_style(k: usize) -> (RGBColor, Dash) {
    let dash = [Dash::Solid, Dash::Dashed, Dash::Dotted][(k / TAB10.len()) % 3];
    (TAB10[k % TAB10.len()], dash)
}

const WIDTH: u32 = 1000;
const TITLE_H: u32 = 64;
const PANEL_H: u32 = 250;
const LEGEND_W: u32 = 210;
const Y_LABEL_W: u32 = 78;
const FONT: &str = "sans-serif";

fn render(log: &Log, panels: &[Panel], title: &str) -> Result<String, String> {
    let height = TITLE_H + PANEL_H * panels.len() as u32;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (WIDTH, height)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (head, body) = root.split_vertically(TITLE_H);
        head.draw_text(
            title,
            &(FONT, 24)
                .into_font()
                .style(FontStyle::Bold)
                .color(&BLACK)
                .pos(Pos::new(HPos::Center, VPos::Top)),
            ((WIDTH / 2) as i32, 10),
        )
        .map_err(err)?;
        head.draw_text(
            &log.summary(),
            &(FONT, 15)
                .into_font()
                .color(&GREY)
                .pos(Pos::new(HPos::Center, VPos::Top)),
            ((WIDTH / 2) as i32, 40),
        )
        .map_err(err)?;
        let (charts, _legends) = body.split_horizontally(WIDTH - LEGEND_W);

        let x_hi = log.x.iter().copied().fold(0.0, f64::max);
        let x_range = 0.0..if x_hi > 0.0 { x_hi } else { 1.0 };
        let x_axis = Axis {
            lo: x_range.start,
            hi: x_range.end,
            log: false,
            bold: linear_ticks(x_range.start, x_range.end, 8),
            light: Vec::new(),
            sci: false,
        };
        let markers = log.rows <= 60;
        let rows = charts.split_evenly((panels.len(), 1));
        let mut plots = Vec::new();
        for (k, (area, panel)) in rows.iter().zip(panels).enumerate() {
            let last = k + 1 == panels.len();
            let (lo, hi) =
                panel
                    .extent()
                    .unwrap_or(if panel.log { (0.1, 10.0) } else { (0.0, 1.0) });
            let ctx = Ctx {
                xs: &log.x,
                x: x_axis.clone(),
                markers,
                bottom: last,
            };
            let y = if panel.log {
                Axis::log(lo, hi)
            } else {
                Axis::linear(lo, hi, 6)
            };
            let plot = draw_panel(area, panel, &ctx, y)?;
            plots.push(plot);
        }

        // Legends, right of each plot; the layer panels share one.
        let x0 = (WIDTH - LEGEND_W) as i32 + 8;
        let mut k = 0;
        while k < panels.len() {
            let mut end = k + 1;
            if panels[k].per_layer {
                while end < panels.len() && panels[end].per_layer {
                    end += 1;
                }
            }
            let mut entries: Vec<(&str, RGBColor, Dash)> = panels[k]
                .series
                .iter()
                .filter(|s| s.ys.iter().any(|v| panels[k].shows(*v)))
                .map(|s| (s.name.as_str(), s.colour, s.dash))
                .collect();
            if let Some((_, label)) = panels[k].reference {
                entries.push((label, GREY, Dash::Dashed));
            }
            if panels[k].best.is_some() {
                entries.push(("best validation", BLACK, Dash::Solid));
            }
            let top = plots[k].1.start + 4;
            let bottom = plots[end - 1].1.end;
            draw_legend(&root, &entries, x0, top, bottom, LEGEND_W as i32 - 12)?;
            k = end;
        }
        root.present().map_err(err)?;
    }
    Ok(svg)
}

struct Ctx<'a> {
    xs: &'a [f64],
    x: Axis,
    markers: bool,
    bottom: bool,
}

type Area<'a> = DrawingArea<SVGBackend<'a>, plotters::coord::Shift>;

/// Draws one panel; gives back its plotting area's pixel range (x, y) on the canvas.
fn draw_panel(
    area: &Area,
    panel: &Panel,
    ctx: &Ctx,
    y: Axis,
) -> Result<(Range<i32>, Range<i32>), String> {
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.caption, (FONT, 17))
        .margin_top(4)
        .margin_right(18)
        .margin_left(6)
        .margin_bottom(4)
        .x_label_area_size(if ctx.bottom { 46 } else { 26 })
        .y_label_area_size(Y_LABEL_W)
        .build_cartesian_2d(ctx.x.clone(), y.clone())
        .map_err(err)?;
    // On a linear axis the ticks' spacing sets the decimals (a range of 18.55–18.60 mm needs
    // two, which three significant figures would round away).
    let step = y
        .bold
        .windows(2)
        .map(|w| w[1] - w[0])
        .fold(f64::INFINITY, f64::min);
    let decimals = if !y.log && step.is_finite() && step > 0.0 {
        Some((-step.log10().floor()).max(0.0) as usize)
    } else {
        None
    };
    let y_label = |v: &f64| match (y.sci, decimals) {
        (true, _) => fmt_sci(*v),
        (false, Some(d)) if d > 0 => format!("{v:.d$}"),
        _ => fmt_num(*v),
    };
    let mut mesh = chart.configure_mesh();
    mesh.x_label_formatter(&|v| fmt_steps(*v))
        .y_label_formatter(&y_label)
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 15))
        .y_desc(panel.y_desc.as_str())
        .bold_line_style(BLACK.mix(0.12))
        .light_line_style(BLACK.mix(0.05));
    if ctx.bottom {
        mesh.x_desc("training steps");
    }
    mesh.draw().map_err(err)?;

    let (x_lo, x_hi) = (ctx.x.lo, ctx.x.hi);
    if let Some((v, label)) = panel.reference {
        chart
            .draw_series(DashedLineSeries::new(
                [(x_lo, v), (x_hi, v)],
                8,
                5,
                GREY.stroke_width(1),
            ))
            .map_err(err)?;
        chart
            .draw_series(std::iter::once(Text::new(
                label,
                (x_hi, v),
                (FONT, 14)
                    .into_font()
                    .color(&GREY)
                    .pos(Pos::new(HPos::Right, VPos::Bottom)),
            )))
            .map_err(err)?;
    }
    for s in &panel.series {
        let style = s.colour.stroke_width(2);
        for seg in segments(ctx.xs, &s.ys, |v| panel.shows(v)) {
            match s.dash {
                Dash::Solid => chart
                    .draw_series(LineSeries::new(seg.iter().copied(), style))
                    .map(|_| ()),
                Dash::Dashed => chart
                    .draw_series(DashedLineSeries::new(seg.iter().copied(), 7, 4, style))
                    .map(|_| ()),
                Dash::Dotted => chart
                    .draw_series(DashedLineSeries::new(seg.iter().copied(), 2, 3, style))
                    .map(|_| ()),
            }
            .map_err(err)?;
            // Dots on the epochs of the main lines (not the references or the many layers).
            let dots = ctx.markers && !panel.per_layer && s.dash == Dash::Solid;
            if dots || seg.len() == 1 {
                chart
                    .draw_series(seg.iter().map(|p| Circle::new(*p, 3, s.colour.filled())))
                    .map_err(err)?;
            }
        }
    }
    if let Some(p) = panel.best.filter(|p| panel.shows(p.1)) {
        chart
            .draw_series(std::iter::once(Circle::new(p, 7, BLACK.stroke_width(2))))
            .map_err(err)?;
    }
    Ok(chart.plotting_area().get_pixel_range())
}

/// The runs of consecutive points the axis can show.
fn segments(xs: &[f64], ys: &[f64], shows: impl Fn(f64) -> bool) -> Vec<Vec<(f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut cur = Vec::new();
    for (&x, &y) in xs.iter().zip(ys) {
        if shows(y) {
            cur.push((x, y));
        } else if !cur.is_empty() {
            out.push(std::mem::take(&mut cur));
        }
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}

/// A legend in columns from (x0, top) down to `bottom`, `width` pixels wide.
fn draw_legend(
    root: &Area,
    entries: &[(&str, RGBColor, Dash)],
    x0: i32,
    top: i32,
    bottom: i32,
    width: i32,
) -> Result<(), String> {
    if entries.is_empty() {
        return Ok(());
    }
    const ROW: i32 = 18;
    const SAMPLE: i32 = 26;
    let per_col = ((bottom - top) / ROW).max(1) as usize;
    let cols = entries.len().div_ceil(per_col);
    let col_w = width / cols as i32;
    // At most 8 px a character at this size; cut names that would run into the next column.
    let max_chars = ((col_w - SAMPLE - 14) / 8).max(3) as usize;
    let font = (FONT, 15)
        .into_font()
        .color(&BLACK)
        .pos(Pos::new(HPos::Left, VPos::Center));
    for (k, (name, colour, dash)) in entries.iter().enumerate() {
        let x = x0 + (k / per_col) as i32 * col_w;
        let y = top + (k % per_col) as i32 * ROW + ROW / 2;
        let style = colour.stroke_width(2);
        let pieces: Vec<(i32, i32)> = match dash {
            Dash::Solid => vec![(0, SAMPLE)],
            Dash::Dashed => vec![(0, 7), (11, 18), (22, SAMPLE)],
            Dash::Dotted => (0..SAMPLE).step_by(5).map(|a| (a, a + 2)).collect(),
        };
        for (a, b) in pieces {
            root.draw(&PathElement::new(vec![(x + a, y), (x + b, y)], style))
                .map_err(err)?;
        }
        // Cut in the middle: layer names differ at their ends (encoder.fc0, encoder.fc1).
        let chars: Vec<char> = name.chars().collect();
        let label: String = if chars.len() > max_chars {
            let head = (max_chars - 1) / 2;
            let tail = max_chars - 1 - head;
            let mut s: String = chars[..head].iter().collect();
            s.push('…');
            s.extend(&chars[chars.len() - tail..]);
            s
        } else {
            name.to_string()
        };
        root.draw_text(&label, &font, (x + SAMPLE + 6, y))
            .map_err(err)?;
    }
    Ok(())
}

fn err(e: impl std::fmt::Display) -> String {
    format!("drawing the curve: {e}")
}

// ---------------------------------------------------------------------------------------
// Axes

/// A linear or log axis with its own ticks: plotters' log axis labels nothing when the range
/// holds no power of ten, and its tick-overriding wrapper has no label formatter for f64.
#[derive(Clone)]
struct Axis {
    lo: f64,
    hi: f64,
    log: bool,
    /// Labelled ticks (with grid lines).
    bold: Vec<f64>,
    /// Further, fainter grid lines.
    light: Vec<f64>,
    /// Label every tick in exponent form (some are too large or small for decimals).
    sci: bool,
}

impl Axis {
    /// A log axis showing [lo, hi] (both positive).
    fn log(lo: f64, hi: f64) -> Axis {
        let (lo, hi) = pad_log(lo, hi);
        let (bold, light) = log_ticks(lo, hi);
        let sci = bold.iter().any(|v| !(1e-2..1e5).contains(&v.abs()));
        Axis {
            lo,
            hi,
            log: true,
            bold,
            light,
            sci,
        }
    }

    /// A linear axis showing [lo, hi] with about `n` ticks.
    fn linear(lo: f64, hi: f64, n: usize) -> Axis {
        let (lo, hi) = pad_linear(lo, hi);
        Axis {
            lo,
            hi,
            log: false,
            bold: linear_ticks(lo, hi, n),
            light: Vec::new(),
            sci: false,
        }
    }
}

impl Ranged for Axis {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, v: &f64, limit: (i32, i32)) -> i32 {
        let (a, b, v) = if self.log {
            (self.lo.ln(), self.hi.ln(), v.ln())
        } else {
            (self.lo, self.hi, *v)
        };
        let t = ((v - a) / (b - a)).clamp(-4.0, 5.0);
        limit.0 + (t * f64::from(limit.1 - limit.0)).round() as i32
    }

    fn key_points<H: KeyPointHint>(&self, hint: H) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            self.light.clone()
        } else {
            self.bold.clone()
        }
    }

    fn range(&self) -> Range<f64> {
        self.lo..self.hi
    }
}

/// A log range around [lo, hi] with a little room either side.
fn pad_log(lo: f64, hi: f64) -> (f64, f64) {
    let (a, b) = (lo.log10(), hi.log10());
    let pad = ((b - a) * 0.06).max(0.04);
    (10f64.powf(a - pad), 10f64.powf(b + pad))
}

fn pad_linear(lo: f64, hi: f64) -> (f64, f64) {
    let span = hi - lo;
    let pad = if span > 0.0 {
        span * 0.08
    } else {
        (hi.abs() * 0.05).max(1e-3)
    };
    (lo - pad, hi + pad)
}

/// Labelled ticks for a log axis over [lo, hi] (powers of ten, or 1-2-5 or 1..9 times
/// them, whichever coarsest set gives at least three; linear ticks when the range is too
/// narrow for any), and the light grid lines (1..9 times the powers of ten).
fn log_ticks(lo: f64, hi: f64) -> (Vec<f64>, Vec<f64>) {
    let mantissas = |set: &[f64]| -> Vec<f64> {
        let mut out = Vec::new();
        for e in (lo.log10().floor() as i32 - 1)..=(hi.log10().ceil() as i32 + 1) {
            for m in set {
                let v = m * 10f64.powi(e);
                // Built from the decimal text so labels and positions agree exactly.
                let v: f64 = format!("{m}e{e}").parse().unwrap_or(v);
                if v >= lo && v <= hi {
                    out.push(v);
                }
            }
        }
        out
    };
    let nine: Vec<f64> = (1..10).map(f64::from).collect();
    let mut decades = mantissas(&[1.0]);
    // Light lines at 2..9 times the powers of ten, or only at the powers over many decades.
    let light = if decades.len() > 6 {
        decades.clone()
    } else {
        mantissas(&nine)
    };
    if decades.len() > 8 {
        let step = decades.len().div_ceil(8);
        decades = decades.into_iter().step_by(step).collect();
    }
    for set in [decades, mantissas(&[1.0, 2.0, 5.0]), mantissas(&nine)] {
        if set.len() >= 3 && set.len() <= 12 {
            return (set, light);
        }
    }
    (linear_ticks(lo, hi, 5), light)
}

/// About `n` round ticks (1, 2 or 5 times a power of ten apart) within [lo, hi].
fn linear_ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let span = hi - lo;
    if span <= 0.0 || !span.is_finite() {
        return vec![lo];
    }
    let raw = span / n as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| span / s <= n as f64)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last).map(|k| k as f64 * step).collect()
}

/// A tick value in at most three significant figures, exponent form when very large or small.
fn fmt_num(v: f64) -> String {
    if !v.is_finite() {
        return format!("{v}");
    }
    let a = v.abs();
    if a == 0.0 {
        return "0".to_string();
    }
    if !(1e-3..1e5).contains(&a) {
        return fmt_sci(v);
    }
    let decimals = (2 - a.log10().floor() as i32).max(0) as usize;
    trim_zeros(&format!("{v:.decimals$}")).to_string()
}

/// Exponent form, three significant figures at most: 1e-4, 2.5e6.
fn fmt_sci(v: f64) -> String {
    let s = format!("{v:.2e}");
    let (m, e) = s.split_once('e').unwrap_or((&s, "0"));
    format!("{}e{e}", trim_zeros(m))
}

fn trim_zeros(s: &str) -> &str {
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.')
    } else {
        s
    }
}

/// Training steps: 750, 1.5k, 2M.
fn fmt_steps(v: f64) -> String {
    let a = v.abs();
    if a >= 1e6 {
        format!("{}M", fmt_num(v / 1e6))
    } else if a >= 1e3 {
        format!("{}k", fmt_num(v / 1e3))
    } else {
        fmt_num(v)
    }
}

// ---------------------------------------------------------------------------------------

/// Writes beside the target and renames over it, so a reader never sees half an SVG.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), String> {
    let name = path
        .file_name()
        .ok_or_else(|| format!("{}: not a file name", path.display()))?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let tmp = dir.join(format!(
        ".{}.{}.tmp",
        name.to_string_lossy(),
        std::process::id()
    ));
    std::fs::write(&tmp, bytes).map_err(|e| format!("cannot write {}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        format!("cannot write {}: {e}", path.display())
    })
}
