//! Markdown tables for reports: a small column-aligned table builder and the cell formats the
//! evaluation uses (rates with exact intervals, bootstrap intervals, p-values, summaries).
//! Formatting only; the numbers come from `checkvla_stats`.

use checkvla_stats::{BootstrapInterval, Rate, Summary};
use serde::{Deserialize, Serialize};

/// Column alignment.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Align {
    #[default]
    Left,
    Right,
    Center,
}

/// A markdown table; cells are plain strings (pipes are escaped on output).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct Table {
    pub headers: Vec<String>,
    pub align: Vec<Align>,
    pub rows: Vec<Vec<String>>,
}

impl Table {
    /// A table whose first column is left-aligned and the others right-aligned.
    pub fn new<S: AsRef<str>>(headers: &[S]) -> Table {
        Table {
            headers: headers.iter().map(|h| h.as_ref().to_string()).collect(),
            align: (0..headers.len())
                .map(|i| if i == 0 { Align::Left } else { Align::Right })
                .collect(),
            rows: Vec::new(),
        }
    }

    /// Appends a row; short rows are padded with empty cells, long ones truncated.
    pub fn push<S: AsRef<str>>(&mut self, cells: &[S]) {
        let mut row: Vec<String> = cells.iter().map(|c| c.as_ref().to_string()).collect();
        row.resize(self.headers.len(), String::new());
        self.rows.push(row);
    }

    /// GitHub-flavoured markdown, columns padded to equal width.
    pub fn to_markdown(&self) -> String {
        let esc = |s: &str| s.replace('|', "\\|").replace('\n', " ");
        let n = self.headers.len();
        let head: Vec<String> = self.headers.iter().map(|h| esc(h)).collect();
        let body: Vec<Vec<String>> = self
            .rows
            .iter()
            .map(|r| r.iter().map(|c| esc(c)).collect())
            .collect();
        let width = |i: usize| {
            body.iter()
                .map(|r| r[i].chars().count())
                .chain(std::iter::once(head[i].chars().count()))
                .max()
                .unwrap_or(0)
                .max(3)
        };
        let widths: Vec<usize> = (0..n).map(width).collect();
        let align = |i: usize| self.align.get(i).copied().unwrap_or_default();
        let pad = |s: &str, i: usize| {
            let fill = widths[i].saturating_sub(s.chars().count());
            match align(i) {
                Align::Left => format!("{s}{}", " ".repeat(fill)),
                Align::Right => format!("{}{s}", " ".repeat(fill)),
                Align::Center => {
                    let l = fill / 2;
                    format!("{}{s}{}", " ".repeat(l), " ".repeat(fill - l))
                }
            }
        };
        let line = |cells: &[String]| {
            let parts: Vec<String> = cells.iter().enumerate().map(|(i, c)| pad(c, i)).collect();
            format!("| {} |\n", parts.join(" | "))
        };
        let mut out = line(&head);
        let rule: Vec<String> = (0..n)
            .map(|i| {
                let d = "-".repeat(widths[i].saturating_sub(1));
                match align(i) {
                    Align::Left => format!(":{d}"),
                    Align::Right => format!("{d}:"),
                    Align::Center => format!(":{}:", "-".repeat(widths[i].saturating_sub(2))),
                }
            })
            .collect();
        out.push_str(&format!("| {} |\n", rule.join(" | ")));
        for r in &body {
            out.push_str(&line(r));
        }
        out
    }
}

/// `42.0% [31.2, 53.4] (21/50)`; `–` when undefined.
pub fn fmt_rate(r: Option<&Rate>) -> String {
    match r {
        Some(r) => format!(
            "{:.1}% [{:.1}, {:.1}] ({}/{})",
            100.0 * r.rate,
            100.0 * r.interval.lo,
            100.0 * r.interval.hi,
            r.count,
            r.total
        ),
        None => "–".into(),
    }
}

/// A difference of proportions in percentage points with its bootstrap interval.
pub fn fmt_diff_pp(b: Option<&BootstrapInterval>) -> String {
    match b {
        Some(b) => format!(
            "{:+.1} pp [{:+.1}, {:+.1}]",
            100.0 * b.estimate,
            100.0 * b.lo,
            100.0 * b.hi
        ),
        None => "–".into(),
    }
}

/// p-values: three significant digits, `<0.001` below.
pub fn fmt_p(p: Option<f64>) -> String {
    match p {
        Some(p) if p < 1e-3 => "<0.001".into(),
        Some(p) => format!("{p:.3}"),
        None => "–".into(),
    }
}

/// `median [q1, q3]`.
pub fn fmt_median_iqr(s: Option<&Summary>) -> String {
    match s {
        Some(s) => format!("{:.3} [{:.3}, {:.3}]", s.median, s.q1, s.q3),
        None => "–".into(),
    }
}

/// A float with `decimals`, `–` when absent or non-finite.
pub fn fmt_f(v: Option<f64>, decimals: usize) -> String {
    match v {
        Some(v) if v.is_finite() => format!("{v:.decimals$}"),
        _ => "–".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn markdown_tables_are_aligned_and_escape_pipes() {
        let mut t = Table::new(&["mode", "success"]);
        t.push(&["check|vla", "0.5"]);
        t.push(&["open_loop"]);
        let md = t.to_markdown();
        let lines: Vec<&str> = md.lines().collect();
        assert_eq!(lines.len(), 4);
        assert!(
            lines[1].starts_with("| :") && lines[1].ends_with(": |"),
            "{md}"
        );
        assert!(md.contains("check\\|vla"));
        let widths: Vec<usize> = lines.iter().map(|l| l.chars().count()).collect();
        assert!(widths.windows(2).all(|w| w[0] == w[1]), "{md}");
        assert_eq!(
            fmt_rate(Rate::new(1, 4).as_ref()).split(' ').next(),
            Some("25.0%")
        );
        assert_eq!(fmt_p(Some(0.0001)), "<0.001");
    }
}
