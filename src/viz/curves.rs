//! `curves.png`: the training log (`log.jsonl`, see the module doc of `src/train/mod.rs`) drawn
//! as one picture of two panels sharing the x axis, epochs as a real number (a step's x is
//! `epoch − 1 + i / pairs`, its 1-based place i in the epoch's order of `pairs` pairs; an epoch
//! line sits at x = epoch):
//! 1. training losses (total, coarse, fine), each a trailing running mean over a twentieth of an
//!    epoch, over the raw total per step as faint dots; the validation losses per epoch;
//! 2. validation metrics per epoch in % (`val_pir`, `val_ir`, `val_fmr`, `val_rr` of the epoch
//!    lines, seen scenes, as lines with square markers; `unseen_pir` ... `unseen_rr`, unseen
//!    scenes, as plain lines of the same colours), the latest value of each in the legend as
//!    `seen/unseen`.
//!
//! The log is read leniently: the picture is a view, so a line that does not parse, or a value
//! that is null or absent, is left out rather than an error. Text uses the built-in 5×7 bitmap font
//! of [`crate::viz::draw::text`] drawn at twice its size. Image rows grow downwards; the plot rectangles are public for tests.

use super::draw::{self, walk_line};
use image::{Rgb, RgbImage};

pub const WIDTH: u32 = 960;
pub const HEIGHT: u32 = 720;

/// A plot area in pixels (left column, top row, size).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rect {
    pub left: i32,
    pub top: i32,
    pub width: i32,
    pub height: i32,
}

/// The training-loss panel's plot area.
pub const LOSS_PLOT: Rect = Rect {
    left: 80,
    top: 50,
    width: 850,
    height: 260,
};
/// The validation-metric panel's plot area.
pub const METRIC_PLOT: Rect = Rect {
    left: 80,
    top: 410,
    width: 850,
    height: 260,
};

/// Curve colours, in legend order.
pub const TOTAL: Rgb<u8> = Rgb([31, 119, 180]);
pub const COARSE: Rgb<u8> = Rgb([255, 127, 14]);
pub const FINE: Rgb<u8> = Rgb([44, 160, 44]);
pub const VAL_COARSE: Rgb<u8> = Rgb([214, 39, 40]);
pub const VAL_FINE: Rgb<u8> = Rgb([148, 103, 189]);
/// The metric colours (PIR, IR, FMR, RR).
pub const METRICS: [(&str, Rgb<u8>); 4] = [
    ("val_pir", Rgb([31, 119, 180])),
    ("val_ir", Rgb([255, 127, 14])),
    ("val_fmr", Rgb([44, 160, 44])),
    ("val_rr", Rgb([214, 39, 40])),
];
/// A metric's legend: its log key without the `val_` prefix.
fn metric_name(key: &str) -> &str {
    key.strip_prefix("val_").unwrap_or(key)
}
/// The unseen-scene key of a seen-scene metric key.
fn unseen_key(key: &str) -> String {
    format!("unseen_{}", metric_name(key))
}
const RAW: Rgb<u8> = Rgb([190, 210, 235]);
const BACKGROUND: Rgb<u8> = Rgb([255, 255, 255]);
const GRID: Rgb<u8> = Rgb([232, 232, 232]);
const INK: Rgb<u8> = Rgb([40, 40, 40]);

/// Text is the 5×7 font at this many pixels per font pixel.
const SCALE: i32 = 2;
const ADVANCE: i32 = draw::GLYPH_ADVANCE as i32 * SCALE;
const TEXT_HEIGHT: i32 = draw::GLYPH_HEIGHT as i32 * SCALE;

/// One trained step: x and its (total, coarse, fine) losses.
struct Step {
    x: f64,
    losses: [f64; 3],
}

/// The log's contents that are drawn.
struct Run {
    steps: Vec<Step>,
    /// (epoch, epoch line) in log order.
    epochs: Vec<(f64, serde_json::Value)>,
    /// Pairs of the first epoch (sets the smoothing window).
    first_epoch_pairs: usize,
}

/// Reads the log. An epoch's length is its count of step lines once its epoch line exists;
/// before that, `pairs_per_epoch`, else the length of the last finished epoch, else the lines
/// so far (the epoch then looks finished).
fn parse(text: &str, pairs_per_epoch: Option<usize>) -> Run {
    let lines: Vec<serde_json::Value> = text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let epoch_of = |v: &serde_json::Value| v["epoch"].as_u64().filter(|&e| e >= 1);
    // Per epoch: the step lines' losses (None for a skipped step) and whether it has finished.
    let mut per_epoch: Vec<(Vec<Option<[f64; 3]>>, bool)> = Vec::new();
    let mut epochs = Vec::new();
    for v in &lines {
        let Some(epoch) = epoch_of(v) else { continue };
        let e = epoch as usize - 1;
        if per_epoch.len() <= e {
            per_epoch.resize(e + 1, (Vec::new(), false));
        }
        match v["kind"].as_str() {
            Some("step") => {
                let value = |key: &str| v[key].as_f64();
                let losses = match (value("loss"), value("coarse"), value("fine")) {
                    (Some(a), Some(b), Some(c)) => Some([a, b, c]),
                    _ => None,
                };
                per_epoch[e].0.push(losses);
            }
            Some("epoch") => {
                per_epoch[e].1 = true;
                epochs.push((epoch as f64, v.clone()));
            }
            _ => {}
        }
    }
    let mut steps = Vec::new();
    let mut last_finished = None;
    for (e, (lines, finished)) in per_epoch.iter().enumerate() {
        let pairs = if *finished {
            last_finished = Some(lines.len());
            lines.len()
        } else {
            pairs_per_epoch.or(last_finished).unwrap_or(lines.len())
        }
        .max(lines.len())
        .max(1);
        for (i, losses) in lines.iter().enumerate() {
            if let Some(losses) = losses {
                let x = e as f64 + (i + 1) as f64 / pairs as f64;
                steps.push(Step { x, losses: *losses });
            }
        }
    }
    let first_epoch_pairs = match per_epoch.first() {
        Some((lines, true)) => lines.len(),
        Some((lines, false)) => pairs_per_epoch.unwrap_or(lines.len()),
        None => 0,
    };
    Run {
        steps,
        epochs,
        first_epoch_pairs,
    }
}

/// The picture of a log (see the module doc); never fails: an empty log gives empty panels that
/// say so.
pub fn render(text: &str, pairs_per_epoch: Option<usize>) -> RgbImage {
    let run = parse(text, pairs_per_epoch);
    let mut img = RgbImage::from_pixel(WIDTH, HEIGHT, BACKGROUND);
    let x_max = run
        .steps
        .iter()
        .map(|s| s.x)
        .chain(run.epochs.iter().map(|e| e.0))
        .fold(1.0f64, f64::max)
        .ceil();
    let x_axis = Axis::nice(0.0, x_max, 8);

    // Panel 1: losses.
    let window = (run.first_epoch_pairs / 20).max(1);
    let smoothed = running_means(&run.steps, window);
    let val = |key: &str| -> Vec<Option<(f64, f64)>> {
        run.epochs
            .iter()
            .map(|(x, v)| v[key].as_f64().map(|y| (*x, y)))
            .collect()
    };
    let (val_coarse, val_fine) = (val("val_coarse"), val("val_fine"));
    let values = smoothed
        .iter()
        .flat_map(|(_, l)| l.iter().copied())
        .chain(val_coarse.iter().chain(&val_fine).flatten().map(|p| p.1));
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    let title = format!("training loss (running mean of {window} steps)");
    text_at(&mut img, LOSS_PLOT.left, LOSS_PLOT.top - 42, &title, INK);
    legend(
        &mut img,
        LOSS_PLOT,
        &[
            ("total", TOTAL),
            ("coarse", COARSE),
            ("fine", FINE),
            ("val coarse", VAL_COARSE),
            ("val fine", VAL_FINE),
        ],
    );
    if lo.is_finite() {
        let y_axis = Axis::nice(lo, hi, 5);
        let plot = Plot {
            rect: LOSS_PLOT,
            x: x_axis,
            y: y_axis,
        };
        plot.frame(&mut img);
        for s in &run.steps {
            if let Some(p) = plot.pixel(s.x, s.losses[0]) {
                put(&mut img, p.0, p.1, RAW);
            }
        }
        for (k, colour) in [TOTAL, COARSE, FINE].into_iter().enumerate() {
            let points: Vec<_> = smoothed.iter().map(|(x, l)| Some((*x, l[k]))).collect();
            plot.polyline(&mut img, &points, colour, false);
        }
        plot.polyline(&mut img, &val_coarse, VAL_COARSE, true);
        plot.polyline(&mut img, &val_fine, VAL_FINE, true);
    } else {
        Plot::empty(&mut img, LOSS_PLOT, x_axis, "no training steps yet");
    }

    // Panel 2: validation metrics.
    let title = "validation metrics (%): squares seen scenes, plain lines unseen scenes";
    text_at(&mut img, METRIC_PLOT.left, METRIC_PLOT.top - 42, title, INK);
    let metric = |key: &str| -> Vec<Option<(f64, f64)>> {
        run.epochs
            .iter()
            .map(|(x, v)| v[key].as_f64().map(|f| (*x, 100.0 * f)))
            .collect()
    };
    let series: Vec<Vec<Option<(f64, f64)>>> = METRICS.iter().map(|(key, _)| metric(key)).collect();
    let unseen: Vec<Vec<Option<(f64, f64)>>> = METRICS
        .iter()
        .map(|(key, _)| metric(&unseen_key(key)))
        .collect();
    // Each metric's name with its latest values, seen/unseen.
    let latest = |points: &[Option<(f64, f64)>]| match points.iter().rev().flatten().next() {
        Some((_, v)) => format!("{v:.1}"),
        None => "-".to_string(),
    };
    let labels: Vec<(String, Rgb<u8>)> = METRICS
        .iter()
        .zip(series.iter().zip(&unseen))
        .map(|((key, colour), (seen, unseen))| {
            let mut label = format!("{} {}", metric_name(key), latest(seen));
            if unseen.iter().any(Option::is_some) {
                label += &format!("/{}", latest(unseen));
            }
            (label, *colour)
        })
        .collect();
    let labels: Vec<(&str, Rgb<u8>)> = labels.iter().map(|(k, c)| (k.as_str(), *c)).collect();
    legend(&mut img, METRIC_PLOT, &labels);
    if series.iter().chain(&unseen).flatten().any(Option::is_some) {
        let plot = Plot {
            rect: METRIC_PLOT,
            x: x_axis,
            y: Axis::nice(0.0, 100.0, 5),
        };
        plot.frame(&mut img);
        for ((points, unseen), (_, colour)) in series.iter().zip(&unseen).zip(METRICS) {
            plot.polyline(&mut img, points, colour, true);
            plot.polyline(&mut img, unseen, colour, false);
        }
    } else {
        Plot::empty(&mut img, METRIC_PLOT, x_axis, "no validation metrics yet");
    }
    img
}

/// (x, [total, coarse, fine]) averaged over the last `window` steps (fewer at the start).
fn running_means(steps: &[Step], window: usize) -> Vec<(f64, [f64; 3])> {
    let mut sums = [0.0f64; 3];
    let mut out = Vec::with_capacity(steps.len());
    for (i, s) in steps.iter().enumerate() {
        for (k, sum) in sums.iter_mut().enumerate() {
            *sum += s.losses[k];
            if i >= window {
                *sum -= steps[i - window].losses[k];
            }
        }
        let n = (i + 1).min(window) as f64;
        out.push((s.x, sums.map(|v| v / n)));
    }
    out
}

/// An axis from `lo` to `hi` with ticks every `step` (a 1, 2 or 5 times a power of ten).
#[derive(Clone, Copy, Debug)]
struct Axis {
    lo: f64,
    hi: f64,
    step: f64,
}

impl Axis {
    /// The range covering [lo, hi] at round ticks, the step the round value nearest to
    /// (hi − lo) / `ticks`; a single value v gets [v − 1, v + 1].
    fn nice(lo: f64, hi: f64, ticks: usize) -> Axis {
        let (lo, hi) = if hi > lo {
            (lo, hi)
        } else {
            (lo - 1.0, hi + 1.0)
        };
        let raw = (hi - lo) / ticks as f64;
        let power = 10f64.powf(raw.log10().floor());
        let step = power
            * match raw / power {
                f if f < 1.5 => 1.0,
                f if f < 3.0 => 2.0,
                f if f < 7.0 => 5.0,
                _ => 10.0,
            };
        Axis {
            lo: (lo / step + 1e-9).floor() * step,
            hi: (hi / step - 1e-9).ceil() * step,
            step,
        }
    }

    /// The tick values and their labels (as many decimals as the step needs).
    fn ticks(&self) -> Vec<(f64, String)> {
        let decimals = (-self.step.log10().floor()).max(0.0) as usize;
        let n = ((self.hi - self.lo) / self.step).round() as i64;
        (0..=n)
            .map(|i| {
                let v = self.lo + i as f64 * self.step;
                // No "-0.0" from a rounding error at zero.
                let v = if v.abs() < 1e-9 * self.step { 0.0 } else { v };
                (v, format!("{v:.decimals$}"))
            })
            .collect()
    }
}

struct Plot {
    rect: Rect,
    x: Axis,
    y: Axis,
}

impl Plot {
    /// The row of value y: `y.hi` at the top row, `y.lo` at the bottom one.
    fn row(&self, y: f64) -> f64 {
        let r = self.rect;
        (r.top as f64 + (self.y.hi - y) / (self.y.hi - self.y.lo) * (r.height - 1) as f64).round()
    }

    /// The pixel of (x, y), or None outside the plot area.
    fn pixel(&self, x: f64, y: f64) -> Option<(i32, i32)> {
        let r = self.rect;
        let (col, row) = (column(r, self.x, x), self.row(y));
        let inside = col >= r.left as f64
            && col < (r.left + r.width) as f64
            && row >= r.top as f64
            && row < (r.top + r.height) as f64;
        inside.then_some((col as i32, row as i32))
    }

    /// Grid lines, the border, and both axes' tick labels.
    fn frame(&self, img: &mut RgbImage) {
        let r = self.rect;
        for (v, label) in self.y.ticks() {
            let row = self.row(v) as i32;
            hline(img, r.left, r.left + r.width - 1, row, GRID);
            let w = label.len() as i32 * ADVANCE;
            text_at(img, r.left - 8 - w, row - TEXT_HEIGHT / 2, &label, INK);
        }
        x_ticks(img, r, self.x);
        border(img, r);
    }

    /// An empty plot area saying `message`.
    fn empty(img: &mut RgbImage, r: Rect, x: Axis, message: &str) {
        x_ticks(img, r, x);
        border(img, r);
        let w = message.len() as i32 * ADVANCE;
        let (col, row) = (r.left + (r.width - w) / 2, r.top + r.height / 2 - 7);
        text_at(img, col, row, message, INK);
    }

    /// Straight segments between consecutive present points (a None breaks the line), with a
    /// square marker on every point when `markers`.
    fn polyline(
        &self,
        img: &mut RgbImage,
        points: &[Option<(f64, f64)>],
        colour: Rgb<u8>,
        markers: bool,
    ) {
        let mut previous: Option<(i32, i32)> = None;
        for p in points {
            let here = p.and_then(|(x, y)| self.pixel(x, y));
            if let (Some(a), Some(b)) = (previous, here) {
                segment(img, a, b, colour, self.rect);
            }
            if let (Some((c, r)), true) = (here, markers) {
                for dr in -3..=3 {
                    for dc in -3..=3 {
                        put_in(img, c + dc, r + dr, colour, self.rect);
                    }
                }
            }
            previous = here;
        }
    }
}

/// The column of value v of axis `x` in `r`: `x.lo` at the left column, `x.hi` at the right.
fn column(r: Rect, x: Axis, v: f64) -> f64 {
    (r.left as f64 + (v - x.lo) / (x.hi - x.lo) * (r.width - 1) as f64).round()
}

fn x_ticks(img: &mut RgbImage, r: Rect, x: Axis) {
    for (v, label) in x.ticks() {
        let col = column(r, x, v) as i32;
        vline(img, col, r.top, r.top + r.height - 1, GRID);
        let w = label.len() as i32 * ADVANCE;
        text_at(img, col - w / 2, r.top + r.height + 8, &label, INK);
    }
    let label = "epoch";
    let w = label.len() as i32 * ADVANCE;
    text_at(
        img,
        r.left + r.width - w,
        r.top + r.height + 8 + TEXT_HEIGHT + 4,
        label,
        INK,
    );
}

fn border(img: &mut RgbImage, r: Rect) {
    let (right, bottom) = (r.left + r.width, r.top + r.height);
    hline(img, r.left - 1, right, r.top - 1, INK);
    hline(img, r.left - 1, right, bottom, INK);
    vline(img, r.left - 1, r.top - 1, bottom, INK);
    vline(img, right, r.top - 1, bottom, INK);
}

/// Colour boxes and names in one row above the plot's right end.
fn legend(img: &mut RgbImage, r: Rect, items: &[(&str, Rgb<u8>)]) {
    let widths: Vec<i32> = items
        .iter()
        .map(|(name, _)| 18 + name.len() as i32 * ADVANCE + 16)
        .collect();
    let mut col = r.left + r.width - widths.iter().sum::<i32>() + 16;
    let row = r.top - 22;
    for ((name, colour), w) in items.iter().zip(widths) {
        for dr in 2..TEXT_HEIGHT - 2 {
            hline(img, col, col + 11, row + dr, *colour);
        }
        text_at(img, col + 18, row, name, INK);
        col += w;
    }
}

/// A 3-pixel-wide line from a to b (col, row), kept inside `clip`.
fn segment(img: &mut RgbImage, a: (i32, i32), b: (i32, i32), colour: Rgb<u8>, clip: Rect) {
    let ends = ((a.1 as i64, a.0 as i64), (b.1 as i64, b.0 as i64));
    walk_line(ends.0, ends.1, |row, col| {
        let (col, row) = (col as i32, row as i32);
        for d in -1..=1 {
            put_in(img, col + d, row, colour, clip);
            put_in(img, col, row + d, colour, clip);
        }
    });
}

fn put(img: &mut RgbImage, col: i32, row: i32, colour: Rgb<u8>) {
    draw::blend(img, row as i64, col as i64, colour, 1.0);
}

fn put_in(img: &mut RgbImage, col: i32, row: i32, colour: Rgb<u8>, clip: Rect) {
    if col >= clip.left
        && col < clip.left + clip.width
        && row >= clip.top
        && row < clip.top + clip.height
    {
        put(img, col, row, colour);
    }
}

fn hline(img: &mut RgbImage, from: i32, to: i32, row: i32, colour: Rgb<u8>) {
    draw::hline(img, row as i64, from as i64..=to as i64, colour);
}

fn vline(img: &mut RgbImage, col: i32, from: i32, to: i32, colour: Rgb<u8>) {
    draw::vline(img, col as i64, from as i64..=to as i64, colour);
}

/// `text` with its top-left corner at (col, row), in the shared bitmap font at [`SCALE`].
fn text_at(img: &mut RgbImage, col: i32, row: i32, text: &str, colour: Rgb<u8>) {
    draw::text(img, [row as i64, col as i64], text, colour, SCALE as i64);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nice_axes() {
        let a = Axis::nice(0.0, 2.0, 5);
        assert_eq!((a.lo, a.hi, a.step), (0.0, 2.0, 0.5));
        let a = Axis::nice(1.0, 1.0, 5);
        assert_eq!((a.lo, a.hi), (0.0, 2.0));
        let a = Axis::nice(0.83, 1.93, 5);
        // Round steps are not exact in binary: 1e-12 is far below any tick's spacing.
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(
            close(a.lo, 0.8) && close(a.hi, 2.0) && close(a.step, 0.2),
            "{a:?}"
        );
        let labels: Vec<String> = a.ticks().into_iter().map(|t| t.1).collect();
        assert_eq!(labels, ["0.8", "1.0", "1.2", "1.4", "1.6", "1.8", "2.0"]);
    }

    #[test]
    fn running_mean_over_the_window() {
        let steps: Vec<Step> = [1.0, 2.0, 3.0, 4.0]
            .iter()
            .map(|&v| Step {
                x: v,
                losses: [v, 2.0 * v, 0.0],
            })
            .collect();
        let means: Vec<f64> = running_means(&steps, 2).iter().map(|m| m.1[0]).collect();
        assert_eq!(means, [1.0, 1.5, 2.5, 3.5]);
    }

    #[test]
    fn an_unfinished_epoch_is_placed_by_the_given_length() {
        let log = "{\"kind\":\"step\",\"epoch\":1,\"loss\":1,\"coarse\":0.5,\"fine\":0.5}\n\
                   {\"kind\":\"step\",\"epoch\":1,\"skipped\":\"x\"}\n\
                   {\"kind\":\"step\",\"epoch\":1,\"loss\":1,\"coarse\":0.5,\"fine\":0.5}\n";
        let xs = |run: Run| run.steps.iter().map(|s| s.x).collect::<Vec<_>>();
        assert_eq!(xs(parse(log, Some(10))), [0.1, 0.3]);
        assert_eq!(xs(parse(log, None)), [1.0 / 3.0, 1.0]);
    }
}
