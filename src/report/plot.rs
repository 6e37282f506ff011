//! PNG plots for reports: line plots (loss curves, per-tick risk r_t against δ_t with onset and
//! trigger markers, rates vs a numeric x with error bars) and category plots (bars or points
//! with error bars, e.g. success per mode). A small self-contained rasteriser with a built-in
//! bitmap font, so output is byte-identical on every machine; not a general plotting library.

use std::path::Path;

use anyhow::{Context, Result};
use checkvla_control::TickTrace;
use serde::{Deserialize, Serialize};

use super::font::{glyph, glyph_offset, GLYPH_H, GLYPH_W};

/// An sRGB colour.
pub type Rgb = [u8; 3];

/// Series colours, in order (colour-blind-friendly, after Okabe-Ito).
pub const PALETTE: [Rgb; 8] = [
    [0, 114, 178],   // blue
    [213, 94, 0],    // vermillion
    [0, 158, 115],   // green
    [204, 121, 167], // purple
    [230, 159, 0],   // orange
    [86, 180, 233],  // sky
    [120, 120, 120], // grey
    [240, 228, 66],  // yellow
];

const WHITE: Rgb = [255, 255, 255];
const BLACK: Rgb = [0, 0, 0];
const GRID: Rgb = [225, 225, 225];
const TEXT_SCALE: usize = 2;
const TITLE_SCALE: usize = 3;

/// An RGB raster.
#[derive(Clone, Debug, PartialEq)]
pub struct Canvas {
    pub width: usize,
    pub height: usize,
    /// (height, width, 3), row-major
    pub pixels: Vec<u8>,
}

impl Canvas {
    pub fn new(width: usize, height: usize) -> Canvas {
        Canvas {
            width,
            height,
            pixels: [255u8; 3].repeat(width * height),
        }
    }

    fn put(&mut self, x: i64, y: i64, c: Rgb) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let i = (y as usize * self.width + x as usize) * 3;
            self.pixels[i..i + 3].copy_from_slice(&c);
        }
    }

    /// Filled rectangle `[x0, x1) × [y0, y1)`.
    pub fn fill_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
        for y in y0.min(y1)..y0.max(y1) {
            for x in x0.min(x1)..x0.max(x1) {
                self.put(x, y, c);
            }
        }
    }

    /// Rectangle outline, 1 px.
    pub fn rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
        self.line(x0, y0, x1, y0, 1, c);
        self.line(x0, y1, x1, y1, 1, c);
        self.line(x0, y0, x0, y1, 1, c);
        self.line(x1, y0, x1, y1, 1, c);
    }

    /// Straight line with a square brush of `width` px.
    pub fn line(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, width: i64, c: Rgb) {
        self.dashed_line(x0, y0, x1, y1, width, c, None, &mut 0.0);
    }

    /// Line whose pattern `(on, off)` in px continues from `phase` (updated), so a polyline
    /// keeps one dash rhythm.
    #[allow(clippy::too_many_arguments)]
    fn dashed_line(
        &mut self,
        x0: i64,
        y0: i64,
        x1: i64,
        y1: i64,
        width: i64,
        c: Rgb,
        dash: Option<(f64, f64)>,
        phase: &mut f64,
    ) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        let step_len = {
            let n = dx.max(-dy).max(1) as f64;
            (((x1 - x0) as f64).hypot((y1 - y0) as f64)) / n
        };
        let lo = -(width - 1) / 2;
        let hi = width / 2;
        // guard against absurd coordinates from bad data
        let mut budget = 20_000i64;
        loop {
            let ink = match dash {
                Some((on, off)) => (*phase % (on + off)) < on,
                None => true,
            };
            if ink {
                for oy in lo..=hi {
                    for ox in lo..=hi {
                        self.put(x + ox, y + oy, c);
                    }
                }
            }
            *phase += step_len;
            if (x == x1 && y == y1) || budget == 0 {
                break;
            }
            budget -= 1;
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Text with its top-left corner at (x, y), glyphs scaled by `scale`.
    pub fn text(&mut self, x: i64, y: i64, s: &str, scale: usize, c: Rgb) {
        let mut cx = x;
        for ch in s.chars() {
            for (row, bits) in glyph(ch).iter().enumerate() {
                let row = row + glyph_offset(ch);
                for (col, b) in bits.bytes().enumerate() {
                    if b == b'#' {
                        let px = cx + (col * scale) as i64;
                        let py = y + (row * scale) as i64;
                        self.fill_rect(px, py, px + scale as i64, py + scale as i64, c);
                    }
                }
            }
            cx += advance(scale) as i64;
        }
    }

    /// Text rotated 90° counter-clockwise (reads bottom to top), its bounding box's
    /// top-left corner at (x, y).
    pub fn text_vertical(&mut self, x: i64, y: i64, s: &str, scale: usize, c: Rgb) {
        let len = text_width(s, scale) as i64;
        let mut cy = y + len;
        for ch in s.chars() {
            for (row, bits) in glyph(ch).iter().enumerate() {
                let row = row + glyph_offset(ch);
                for (col, b) in bits.bytes().enumerate() {
                    if b == b'#' {
                        let px = x + (row * scale) as i64;
                        let py = cy - ((col + 1) * scale) as i64;
                        self.fill_rect(px, py, px + scale as i64, py + scale as i64, c);
                    }
                }
            }
            cy -= advance(scale) as i64;
        }
    }

    /// Encodes as an 8-bit RGB PNG.
    pub fn to_png(&self) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, self.width as u32, self.height as u32);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header().context("writing the PNG header")?;
            w.write_image_data(&self.pixels)
                .context("encoding PNG pixels")?;
        }
        Ok(out)
    }

    /// Writes the PNG atomically (temporary file, then rename); creates parent directories.
    pub fn write_png(&self, path: &Path) -> Result<()> {
        let bytes = self.to_png()?;
        write_atomic(path, &bytes)
    }
}

/// Writes `bytes` to `path` through a temporary sibling file and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let tmp = path.with_extension(format!(
        "{}.tmp",
        path.extension().and_then(|e| e.to_str()).unwrap_or("")
    ));
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(())
}

fn advance(scale: usize) -> usize {
    (GLYPH_W + 1) * scale
}

/// Width in px of `s` at `scale`.
pub fn text_width(s: &str, scale: usize) -> usize {
    let n = s.chars().count();
    if n == 0 {
        0
    } else {
        n * advance(scale) - scale
    }
}

fn text_height(scale: usize) -> usize {
    GLYPH_H * scale
}

// ---- axes ----------------------------------------------------------------------------------

/// "Nice" tick positions covering [lo, hi] (steps 1, 2, 2.5, 5 × 10^k), about `target` of them.
pub fn nice_ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite()) || hi <= lo {
        return vec![lo];
    }
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil();
    let mut out = Vec::new();
    let mut k = first;
    while k * step <= hi + step * 1e-9 && out.len() < 100 {
        // snap to the step's decimal grid so labels and positions are exact decimals
        let scale = 10f64.powi((2 - step.log10().floor() as i32).clamp(0, 300));
        let v = (k * step * scale).round() / scale;
        out.push(if v.abs() < step * 1e-9 { 0.0 } else { v });
        k += 1.0;
    }
    out
}

/// Tick label with as many decimals as the spacing needs.
pub fn format_tick(v: f64, step: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    if v.abs() >= 1e6 || v.abs() < 1e-4 {
        return format!("{v:.1e}");
    }
    let decimals = if step > 0.0 && step.is_finite() {
        (-(step.log10().floor())).max(0.0) as usize
    } else {
        2
    };
    let decimals = if (step * 10f64.powi(decimals as i32)).fract().abs() > 1e-6 {
        decimals + 1
    } else {
        decimals
    };
    format!("{v:.decimals$}")
}

fn log_ticks(lo: f64, hi: f64) -> Vec<f64> {
    let (a, b) = (lo.log10().floor() as i32, hi.log10().ceil() as i32);
    let mut out = Vec::new();
    let span = (hi / lo).log10();
    for e in a..=b {
        let base = 10f64.powi(e);
        let mults: &[f64] = if span <= 2.5 {
            &[1.0, 2.0, 5.0]
        } else {
            &[1.0]
        };
        for m in mults {
            let v = m * base;
            if v >= lo * (1.0 - 1e-9) && v <= hi * (1.0 + 1e-9) {
                out.push(v);
            }
        }
    }
    out
}

fn format_log_tick(v: f64) -> String {
    if (1e-3..1e5).contains(&v) {
        let s = format!("{v:.3}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        format!("{v:.0e}")
    }
}

#[derive(Clone, Copy, Debug)]
struct Axis {
    lo: f64,
    hi: f64,
    log: bool,
    /// pixel span
    p0: f64,
    p1: f64,
}

impl Axis {
    fn map(&self, v: f64) -> f64 {
        let (a, b, v) = if self.log {
            (self.lo.log10(), self.hi.log10(), v.log10())
        } else {
            (self.lo, self.hi, v)
        };
        let t = if b > a { (v - a) / (b - a) } else { 0.5 };
        self.p0 + t * (self.p1 - self.p0)
    }
    fn ticks(&self) -> Vec<(f64, String)> {
        if self.log {
            log_ticks(self.lo, self.hi)
                .into_iter()
                .map(|v| (v, format_log_tick(v)))
                .collect()
        } else {
            let t = nice_ticks(self.lo, self.hi, 6);
            let step = if t.len() > 1 { t[1] - t[0] } else { 1.0 };
            t.into_iter().map(|v| (v, format_tick(v, step))).collect()
        }
    }
}

/// Data range padded by 5% (or ±0.5 / ±10% when degenerate).
fn padded_range(values: impl Iterator<Item = f64>, log: bool) -> Option<(f64, f64)> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite() && (!log || *v > 0.0)) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return None;
    }
    if log {
        let (a, b) = (lo.log10(), hi.log10());
        let pad = ((b - a) * 0.05).max(0.05);
        return Some((10f64.powf(a - pad), 10f64.powf(b + pad)));
    }
    if hi - lo < 1e-12 {
        let d = if lo.abs() > 1e-12 {
            lo.abs() * 0.1
        } else {
            0.5
        };
        return Some((lo - d, hi + d));
    }
    let pad = (hi - lo) * 0.05;
    Some((lo - pad, hi + pad))
}

// ---- line plots ----------------------------------------------------------------------------

/// How a series is drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SeriesStyle {
    #[default]
    Line,
    Points,
    LinePoints,
    /// Piecewise constant, holding each value until the next x.
    Step,
}

/// One labelled series. Non-finite y values break the line.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Series {
    pub label: String,
    /// (x, y)
    pub points: Vec<[f64; 2]>,
    /// Optional (lo, hi) error bar per point (same length as `points`).
    pub errors: Option<Vec<[f64; 2]>>,
    pub style: SeriesStyle,
    pub dashed: bool,
    /// `None`: the next palette colour.
    pub color: Option<Rgb>,
}

impl Series {
    pub fn line(label: &str, points: Vec<[f64; 2]>) -> Series {
        Series {
            label: label.into(),
            points,
            errors: None,
            style: SeriesStyle::Line,
            dashed: false,
            color: None,
        }
    }
}

/// A vertical marker line at x (e.g. perturbation onset, trigger tick).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VMarker {
    pub x: f64,
    pub label: String,
    pub color: Rgb,
    pub dashed: bool,
}

/// A line plot.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LinePlot {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    pub markers: Vec<VMarker>,
    pub x_range: Option<(f64, f64)>,
    pub y_range: Option<(f64, f64)>,
    pub log_y: bool,
    pub width: usize,
    pub height: usize,
}

impl LinePlot {
    pub fn new(title: &str, x_label: &str, y_label: &str) -> LinePlot {
        LinePlot {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            series: Vec::new(),
            markers: Vec::new(),
            x_range: None,
            y_range: None,
            log_y: false,
            width: 960,
            height: 600,
        }
    }
}

struct Frame {
    left: i64,
    top: i64,
    right: i64,
    bottom: i64,
}

/// Title, frame, grid, ticks and axis labels; returns the plot area.
fn draw_frame(
    c: &mut Canvas,
    title: &str,
    x_label: &str,
    y_label: &str,
    y_ticks: &[(f64, String)],
    extra_bottom: usize,
) -> Frame {
    let s = TEXT_SCALE;
    let widest = y_ticks
        .iter()
        .map(|(_, l)| text_width(l, s))
        .max()
        .unwrap_or(0);
    let left = (16 + text_height(s) + 12 + widest + 10) as i64;
    let top = (16 + text_height(TITLE_SCALE) + 16) as i64;
    let right = c.width as i64 - 24;
    let bottom =
        c.height as i64 - (12 + text_height(s) + 14 + text_height(s) + 10 + extra_bottom) as i64;
    let tw = text_width(title, TITLE_SCALE) as i64;
    c.text(
        ((c.width as i64 - tw) / 2).max(4),
        16,
        title,
        TITLE_SCALE,
        BLACK,
    );
    let xw = text_width(x_label, s) as i64;
    c.text(
        left + ((right - left - xw) / 2).max(0),
        c.height as i64 - 12 - text_height(s) as i64,
        x_label,
        s,
        BLACK,
    );
    let yw = text_width(y_label, s) as i64;
    c.text_vertical(
        16,
        top + ((bottom - top - yw) / 2).max(0),
        y_label,
        s,
        BLACK,
    );
    Frame {
        left,
        top,
        right,
        bottom,
    }
}

fn draw_y_ticks(c: &mut Canvas, f: &Frame, ax: &Axis, ticks: &[(f64, String)]) {
    let s = TEXT_SCALE;
    for (v, label) in ticks {
        let y = ax.map(*v).round() as i64;
        if y < f.top || y > f.bottom {
            continue;
        }
        c.line(f.left + 1, y, f.right - 1, y, 1, GRID);
        c.line(f.left - 6, y, f.left, y, 1, BLACK);
        let w = text_width(label, s) as i64;
        c.text(
            f.left - 10 - w,
            y - (text_height(s) / 2) as i64,
            label,
            s,
            BLACK,
        );
    }
}

/// Renders a line plot.
pub fn render_line_plot(p: &LinePlot) -> Result<Canvas> {
    anyhow::ensure!(
        p.width >= 200 && p.height >= 150 && p.width <= 8000 && p.height <= 8000,
        "plot size {}x{} is outside 200x150 .. 8000x8000",
        p.width,
        p.height
    );
    let xs = p.series.iter().flat_map(|s| s.points.iter().map(|q| q[0]));
    let xs = xs.chain(p.markers.iter().map(|m| m.x));
    let (x_lo, x_hi) = p
        .x_range
        .or_else(|| padded_range(xs, false))
        .unwrap_or((0.0, 1.0));
    let ys = p.series.iter().flat_map(|s| {
        let e = s.errors.iter().flatten().flat_map(|e| [e[0], e[1]]);
        s.points.iter().map(|q| q[1]).chain(e).collect::<Vec<_>>()
    });
    let (y_lo, y_hi) = p
        .y_range
        .or_else(|| padded_range(ys, p.log_y))
        .unwrap_or(if p.log_y { (0.1, 10.0) } else { (0.0, 1.0) });
    anyhow::ensure!(
        x_hi > x_lo && y_hi > y_lo && (!p.log_y || y_lo > 0.0),
        "empty or invalid axis range x [{x_lo}, {x_hi}], y [{y_lo}, {y_hi}]"
    );
    let mut c = Canvas::new(p.width, p.height);
    let mut y_axis = Axis {
        lo: y_lo,
        hi: y_hi,
        log: p.log_y,
        p0: 0.0,
        p1: 0.0,
    };
    let y_ticks = y_axis.ticks();
    let f = draw_frame(&mut c, &p.title, &p.x_label, &p.y_label, &y_ticks, 0);
    y_axis.p0 = f.bottom as f64;
    y_axis.p1 = f.top as f64;
    let x_axis = Axis {
        lo: x_lo,
        hi: x_hi,
        log: false,
        p0: f.left as f64,
        p1: f.right as f64,
    };
    draw_y_ticks(&mut c, &f, &y_axis, &y_ticks);
    let s = TEXT_SCALE;
    for (v, label) in x_axis.ticks() {
        let x = x_axis.map(v).round() as i64;
        if x < f.left || x > f.right {
            continue;
        }
        c.line(x, f.top + 1, x, f.bottom - 1, 1, GRID);
        c.line(x, f.bottom, x, f.bottom + 6, 1, BLACK);
        let w = text_width(&label, s) as i64;
        c.text(x - w / 2, f.bottom + 10, &label, s, BLACK);
    }
    let clip = |x: f64, y: f64| -> (i64, i64) {
        (
            x.clamp(f.left as f64 - 2.0, f.right as f64 + 2.0).round() as i64,
            y.clamp(f.top as f64 - 2.0, f.bottom as f64 + 2.0).round() as i64,
        )
    };
    let mut legend: Vec<LegendItem> = Vec::new();
    for m in &p.markers {
        let x = x_axis.map(m.x).round() as i64;
        if x >= f.left && x <= f.right {
            let dash = m.dashed.then_some((8.0, 6.0));
            c.dashed_line(x, f.top, x, f.bottom, 2, m.color, dash, &mut 0.0);
        }
        if !m.label.is_empty() {
            legend.push((
                m.label.clone(),
                m.color,
                if m.dashed {
                    Swatch::Dashed
                } else {
                    Swatch::Line
                },
            ));
        }
    }
    for (i, sr) in p.series.iter().enumerate() {
        let color = sr.color.unwrap_or(PALETTE[i % PALETTE.len()]);
        let dash = sr.dashed.then_some((10.0, 6.0));
        let mut phase = 0.0;
        let pts: Vec<Option<(f64, f64)>> = sr
            .points
            .iter()
            .map(|q| {
                let ok = q[0].is_finite() && q[1].is_finite() && (!p.log_y || q[1] > 0.0);
                ok.then(|| (x_axis.map(q[0]), y_axis.map(q[1])))
            })
            .collect();
        if matches!(
            sr.style,
            SeriesStyle::Line | SeriesStyle::LinePoints | SeriesStyle::Step
        ) {
            for w in pts.windows(2) {
                if let (Some(a), Some(b)) = (w[0], w[1]) {
                    let (ax, ay) = clip(a.0, a.1);
                    let (bx, by) = clip(b.0, b.1);
                    if sr.style == SeriesStyle::Step {
                        c.dashed_line(ax, ay, bx, ay, 2, color, dash, &mut phase);
                        c.dashed_line(bx, ay, bx, by, 2, color, dash, &mut phase);
                    } else {
                        c.dashed_line(ax, ay, bx, by, 2, color, dash, &mut phase);
                    }
                }
            }
        }
        if let Some(errs) = &sr.errors {
            for (q, e) in sr.points.iter().zip(errs) {
                if !(q[0].is_finite() && e[0].is_finite() && e[1].is_finite()) {
                    continue;
                }
                if p.log_y && (e[0] <= 0.0 || e[1] <= 0.0) {
                    continue;
                }
                let (x, y0) = clip(x_axis.map(q[0]), y_axis.map(e[0]));
                let (_, y1) = clip(x_axis.map(q[0]), y_axis.map(e[1]));
                c.line(x, y0, x, y1, 2, color);
                c.line(x - 6, y0, x + 6, y0, 2, color);
                c.line(x - 6, y1, x + 6, y1, 2, color);
            }
        }
        let show_points =
            matches!(sr.style, SeriesStyle::Points | SeriesStyle::LinePoints) || pts.len() == 1;
        if show_points {
            for (x, y) in pts.iter().flatten() {
                let (x, y) = clip(*x, *y);
                c.fill_rect(x - 4, y - 4, x + 5, y + 5, color);
            }
        }
        if !sr.label.is_empty() {
            let swatch = match (sr.style, sr.dashed) {
                (SeriesStyle::Points, _) => Swatch::Point,
                (_, true) => Swatch::Dashed,
                (_, false) => Swatch::Line,
            };
            legend.push((sr.label.clone(), color, swatch));
        }
    }
    c.rect(f.left, f.top, f.right, f.bottom, BLACK);
    let data: Vec<(i64, i64)> = p
        .series
        .iter()
        .flat_map(|sr| sr.points.iter())
        .filter(|q| q[0].is_finite() && q[1].is_finite() && (!p.log_y || q[1] > 0.0))
        .map(|q| clip(x_axis.map(q[0]), y_axis.map(q[1])))
        .collect();
    draw_legend(&mut c, &f, &legend, &data);
    Ok(c)
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Swatch {
    Line,
    Dashed,
    Point,
    Box,
}

type LegendItem = (String, Rgb, Swatch);

/// Legend box in the plot corner that covers the fewest data points.
fn draw_legend(c: &mut Canvas, f: &Frame, items: &[LegendItem], data: &[(i64, i64)]) {
    if items.is_empty() {
        return;
    }
    let s = TEXT_SCALE;
    let row_h = (text_height(s) + 8) as i64;
    let swatch = 34i64;
    let w = items
        .iter()
        .map(|(l, ..)| text_width(l, s) as i64)
        .max()
        .unwrap_or(0)
        + swatch
        + 30;
    let h = row_h * items.len() as i64 + 10;
    let corners = [
        (f.right - w - 10, f.top + 10),
        (f.left + 10, f.top + 10),
        (f.right - w - 10, f.bottom - h - 10),
        (f.left + 10, f.bottom - h - 10),
    ];
    let (x0, y0) = corners
        .iter()
        .copied()
        .min_by_key(|&(x0, y0)| {
            data.iter()
                .filter(|&&(x, y)| x >= x0 - 4 && x <= x0 + w + 4 && y >= y0 - 4 && y <= y0 + h + 4)
                .count()
        })
        .unwrap_or(corners[0]);
    c.fill_rect(x0, y0, x0 + w, y0 + h, WHITE);
    c.rect(x0, y0, x0 + w, y0 + h, [150, 150, 150]);
    for (i, (label, color, swatch_kind)) in items.iter().enumerate() {
        let y = y0 + 6 + row_h * i as i64;
        let mid = y + (text_height(s) / 2) as i64;
        match swatch_kind {
            Swatch::Point => {
                let cx = x0 + 10 + swatch / 2;
                c.fill_rect(cx - 4, mid - 4, cx + 5, mid + 5, *color);
            }
            Swatch::Box => c.fill_rect(x0 + 10, mid - 7, x0 + 10 + swatch, mid + 8, *color),
            Swatch::Line | Swatch::Dashed => {
                let dash = (*swatch_kind == Swatch::Dashed).then_some((8.0, 5.0));
                c.dashed_line(
                    x0 + 10,
                    mid,
                    x0 + 10 + swatch,
                    mid,
                    3,
                    *color,
                    dash,
                    &mut 0.0,
                );
            }
        }
        c.text(x0 + 20 + swatch, y, label, s, BLACK);
    }
}

// ---- category plots ------------------------------------------------------------------------

/// A value with an optional (lo, hi) interval.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    pub value: f64,
    pub lo: Option<f64>,
    pub hi: Option<f64>,
}

impl Estimate {
    pub fn with_interval(value: f64, lo: f64, hi: f64) -> Estimate {
        Estimate {
            value,
            lo: Some(lo),
            hi: Some(hi),
        }
    }
}

/// One group of a category plot (e.g. "clean" or "perturbed"): one estimate per category.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CategoryGroup {
    pub label: String,
    /// One per category; `None` = not measured.
    pub values: Vec<Option<Estimate>>,
    pub color: Option<Rgb>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum CategoryStyle {
    #[default]
    Bars,
    Points,
}

/// Grouped bars (or points) with error bars over named categories.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CategoryPlot {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub categories: Vec<String>,
    pub groups: Vec<CategoryGroup>,
    pub y_range: Option<(f64, f64)>,
    pub style: CategoryStyle,
    /// Print each value above its bar.
    pub annotate: bool,
    pub width: usize,
    pub height: usize,
}

impl CategoryPlot {
    pub fn new(title: &str, x_label: &str, y_label: &str) -> CategoryPlot {
        CategoryPlot {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            categories: Vec::new(),
            groups: Vec::new(),
            y_range: None,
            style: CategoryStyle::Bars,
            annotate: true,
            width: 960,
            height: 600,
        }
    }

    /// Sets the y range (builder style).
    pub fn with_range(mut self, range: (f64, f64)) -> CategoryPlot {
        self.y_range = Some(range);
        self
    }
}

/// Splits `s` into lines no wider than `max_px` at spaces, `_` and `-` (at most 3 lines).
fn wrap_label(s: &str, scale: usize, max_px: usize) -> Vec<String> {
    let mut lines: Vec<String> = Vec::new();
    let mut cur = String::new();
    let mut word = String::new();
    let flush = |cur: &mut String, word: &mut String, lines: &mut Vec<String>| {
        if !cur.is_empty() && text_width(&format!("{cur}{word}"), scale) > max_px {
            lines.push(std::mem::take(cur).trim_end().to_string());
        }
        cur.push_str(word);
        word.clear();
    };
    for ch in s.chars() {
        word.push(ch);
        if ch == ' ' || ch == '_' || ch == '-' {
            flush(&mut cur, &mut word, &mut lines);
        }
    }
    flush(&mut cur, &mut word, &mut lines);
    if !cur.is_empty() {
        lines.push(cur);
    }
    lines.truncate(3);
    lines
}

/// Widest category label line in a slot of `slot` px (keeps a gap between neighbours).
fn label_px(slot: f64) -> usize {
    (slot * 0.9 - 12.0).max(24.0) as usize
}

/// Renders a category plot.
pub fn render_category_plot(p: &CategoryPlot) -> Result<Canvas> {
    anyhow::ensure!(
        p.width >= 200 && p.height >= 150 && p.width <= 8000 && p.height <= 8000,
        "plot size {}x{} is outside 200x150 .. 8000x8000",
        p.width,
        p.height
    );
    anyhow::ensure!(!p.categories.is_empty(), "a category plot needs categories");
    for g in &p.groups {
        anyhow::ensure!(
            g.values.len() == p.categories.len(),
            "group `{}` has {} values for {} categories",
            g.label,
            g.values.len(),
            p.categories.len()
        );
    }
    let all = p.groups.iter().flat_map(|g| g.values.iter().flatten());
    let vals: Vec<f64> = all
        .flat_map(|e| [Some(e.value), e.lo, e.hi])
        .flatten()
        .chain(std::iter::once(0.0))
        .collect();
    let (y_lo, y_hi) = p
        .y_range
        .or_else(|| {
            // bars start at zero; headroom for the annotations above the error bars
            let finite = vals.iter().copied().filter(|v| v.is_finite());
            let lo = finite.clone().fold(0.0f64, f64::min);
            let hi = finite.fold(0.0f64, f64::max);
            let span = if hi - lo > 1e-12 { hi - lo } else { 1.0 };
            Some((
                if lo < 0.0 { lo - 0.1 * span } else { 0.0 },
                hi + 0.15 * span,
            ))
        })
        .unwrap_or((0.0, 1.0));
    anyhow::ensure!(
        y_hi.is_finite() && y_lo.is_finite() && y_hi > y_lo,
        "invalid y range [{y_lo}, {y_hi}]"
    );
    let s = TEXT_SCALE;
    let mut c = Canvas::new(p.width, p.height);
    let mut y_axis = Axis {
        lo: y_lo,
        hi: y_hi,
        log: false,
        p0: 0.0,
        p1: 0.0,
    };
    let y_ticks = y_axis.ticks();
    // room for up to 3 lines of category labels
    let slot_guess = (p.width - 160) / p.categories.len();
    let label_lines = p
        .categories
        .iter()
        .map(|l| wrap_label(l, s, label_px(slot_guess as f64)).len())
        .max()
        .unwrap_or(1)
        .max(1);
    let extra = (label_lines - 1) * (text_height(s) + 4);
    let f = draw_frame(&mut c, &p.title, &p.x_label, &p.y_label, &y_ticks, extra);
    y_axis.p0 = f.bottom as f64;
    y_axis.p1 = f.top as f64;
    draw_y_ticks(&mut c, &f, &y_axis, &y_ticks);
    let n_cat = p.categories.len() as f64;
    let slot = (f.right - f.left) as f64 / n_cat;
    let n_grp = p.groups.len().max(1) as f64;
    let bar_w = (slot * 0.8 / n_grp).min(120.0);
    let zero = y_axis.map(0f64.clamp(y_lo, y_hi)).round() as i64;
    let mut data_px = Vec::new();
    for (ci, label) in p.categories.iter().enumerate() {
        let cx = f.left as f64 + slot * (ci as f64 + 0.5);
        for (li, line) in wrap_label(label, s, label_px(slot)).iter().enumerate() {
            let w = text_width(line, s) as i64;
            let y = f.bottom + 10 + (li * (text_height(s) + 4)) as i64;
            c.text(cx.round() as i64 - w / 2, y, line, s, BLACK);
        }
        c.line(
            cx.round() as i64,
            f.bottom,
            cx.round() as i64,
            f.bottom + 6,
            1,
            BLACK,
        );
        for (gi, g) in p.groups.iter().enumerate() {
            let Some(e) = g.values[ci] else { continue };
            if !e.value.is_finite() {
                continue;
            }
            let color = g.color.unwrap_or(PALETTE[gi % PALETTE.len()]);
            let x0 = cx - bar_w * n_grp / 2.0 + bar_w * gi as f64;
            let xm = (x0 + bar_w / 2.0).round() as i64;
            let yv = y_axis
                .map(e.value)
                .clamp(f.top as f64, f.bottom as f64)
                .round() as i64;
            data_px.push((xm, yv));
            match p.style {
                CategoryStyle::Bars => {
                    let (a, b) = ((x0 + 2.0).round() as i64, (x0 + bar_w - 2.0).round() as i64);
                    c.fill_rect(a, yv.min(zero), b, yv.max(zero) + 1, color);
                    // the bar's body counts as occupied for the legend placement
                    let mut y = yv.min(zero);
                    while y <= yv.max(zero) {
                        data_px.extend([(a, y), (xm, y), (b, y)]);
                        y += 8;
                    }
                }
                CategoryStyle::Points => c.fill_rect(xm - 5, yv - 5, xm + 6, yv + 6, color),
            }
            let mut top_px = yv;
            if let (Some(lo), Some(hi)) = (e.lo, e.hi) {
                if lo.is_finite() && hi.is_finite() {
                    let y0 = y_axis.map(lo).clamp(f.top as f64, f.bottom as f64).round() as i64;
                    let y1 = y_axis.map(hi).clamp(f.top as f64, f.bottom as f64).round() as i64;
                    let ink = [40, 40, 40];
                    c.line(xm, y0, xm, y1, 2, ink);
                    c.line(xm - 7, y0, xm + 7, y0, 2, ink);
                    c.line(xm - 7, y1, xm + 7, y1, 2, ink);
                    top_px = top_px.min(y1);
                    data_px.push((xm, y1));
                }
            }
            if p.annotate {
                let txt = format_tick(e.value, 0.01);
                let w = text_width(&txt, s) as i64;
                let y = (top_px - 6 - text_height(s) as i64).max(f.top + 2);
                c.text(xm - w / 2, y, &txt, s, BLACK);
                data_px.push((xm, y));
            }
        }
    }
    if y_lo < 0.0 && y_hi > 0.0 {
        c.line(f.left, zero, f.right, zero, 1, BLACK);
    }
    c.rect(f.left, f.top, f.right, f.bottom, BLACK);
    let legend: Vec<LegendItem> = p
        .groups
        .iter()
        .enumerate()
        .filter(|(_, g)| !g.label.is_empty())
        .map(|(i, g)| {
            (
                g.label.clone(),
                g.color.unwrap_or(PALETTE[i % PALETTE.len()]),
                if p.style == CategoryStyle::Bars {
                    Swatch::Box
                } else {
                    Swatch::Point
                },
            )
        })
        .collect();
    draw_legend(&mut c, &f, &legend, &data_px);
    Ok(c)
}

/// Renders and writes a line plot.
pub fn write_line_plot(path: &Path, p: &LinePlot) -> Result<()> {
    render_line_plot(p)
        .with_context(|| format!("plotting `{}`", p.title))?
        .write_png(path)
}

/// Renders and writes a category plot.
pub fn write_category_plot(path: &Path, p: &CategoryPlot) -> Result<()> {
    render_category_plot(p)
        .with_context(|| format!("plotting `{}`", p.title))?
        .write_png(path)
}

// ---- ready-made plots ----------------------------------------------------------------------

/// Training loss curves: one (label, [(step, loss)]) per curve; log scale when every loss is
/// positive and they span more than a decade.
pub fn loss_curves_plot(title: &str, curves: &[(String, Vec<[f64; 2]>)]) -> LinePlot {
    let mut p = LinePlot::new(title, "step", "loss");
    let ys: Vec<f64> = curves
        .iter()
        .flat_map(|(_, c)| c.iter().map(|q| q[1]))
        .filter(|v| v.is_finite())
        .collect();
    let lo = ys.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = ys.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    p.log_y = lo > 0.0 && hi / lo > 10.0;
    if p.log_y {
        p.y_label = "loss (log scale)".into();
    }
    p.series = curves
        .iter()
        .map(|(label, pts)| Series::line(label, pts.clone()))
        .collect();
    p
}

/// Per-tick risk r_t with the threshold δ_t (dashed), the perturbation onset and the
/// trigger/alarm ticks as vertical markers. Non-finite thresholds (no calibration, open loop)
/// leave gaps.
pub fn risk_trace_plot(
    title: &str,
    trace: &[TickTrace],
    onset_tick: Option<u64>,
    trigger_ticks: &[u64],
) -> LinePlot {
    let mut p = LinePlot::new(title, "control tick (100 ms)", "risk");
    let risk: Vec<[f64; 2]> = trace
        .iter()
        .map(|t| [t.tick as f64, t.risk as f64])
        .collect();
    let delta: Vec<[f64; 2]> = trace
        .iter()
        .map(|t| [t.tick as f64, t.threshold as f64])
        .collect();
    let mut r = Series::line("risk r_t", risk);
    r.color = Some(PALETTE[0]);
    let mut d = Series::line("threshold δ_t", delta);
    d.color = Some(PALETTE[1]);
    d.dashed = true;
    p.series = vec![r, d];
    if let Some(t) = onset_tick {
        p.markers.push(VMarker {
            x: t as f64,
            label: format!("onset (tick {t})"),
            color: PALETTE[2],
            dashed: false,
        });
    }
    for (i, &t) in trigger_ticks.iter().enumerate() {
        p.markers.push(VMarker {
            x: t as f64,
            label: if i == 0 {
                format!("trigger (tick {t})")
            } else {
                String::new()
            },
            color: PALETTE[3],
            dashed: true,
        });
    }
    let max_y = trace
        .iter()
        .flat_map(|t| [t.risk, t.threshold])
        .filter(|v| v.is_finite())
        .fold(0.0f32, f32::max) as f64;
    p.y_range = Some((0.0, (max_y * 1.1).max(1.0)));
    p
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nice_ticks_cover_the_range_with_round_steps() {
        let t = nice_ticks(0.0, 1.0, 5);
        assert_eq!(t, vec![0.0, 0.2, 0.4, 0.6, 0.8, 1.0]);
        let t = nice_ticks(-3.0, 397.0, 6);
        assert!(t.first().copied().unwrap() >= -3.0 && t.last().copied().unwrap() <= 397.0);
        assert_eq!(format_tick(0.25, 0.25), "0.25");
        assert_eq!(format_tick(100.0, 50.0), "100");
    }

    #[test]
    fn labels_wrap_at_separators() {
        let l = wrap_label("wait_for_boundary", TEXT_SCALE, 100);
        assert!(l.len() >= 2 && l.concat() == "wait_for_boundary", "{l:?}");
    }

    #[test]
    fn bad_plots_are_errors_not_panics() {
        let mut p = LinePlot::new("t", "x", "y");
        p.width = 10;
        assert!(render_line_plot(&p).is_err());
        let mut p = LinePlot::new("t", "x", "y");
        p.log_y = true;
        p.series = vec![Series::line("a", vec![[0.0, -1.0], [1.0, f64::NAN]])];
        assert!(render_line_plot(&p).is_ok());
        let mut c = CategoryPlot::new("t", "x", "y");
        assert!(render_category_plot(&c).is_err());
        c.categories = vec!["a".into()];
        c.groups = vec![CategoryGroup {
            label: "g".into(),
            values: vec![],
            color: None,
        }];
        assert!(render_category_plot(&c).is_err());
    }
}
