//! The diff as text: a full report, one screen (`--stat`) and a Markdown changelog section.

use std::fmt::Write;

use super::counts::CountRow;
use super::lineage::Relation;
use super::summary::Summary;
use super::VersionDiff;

/// Paper names of the Table 2 columns.
fn metric_name(metric: &str) -> &str {
    match metric {
        "subjects_ok" => "Successful subjects",
        "subjects_failed" => "Failed subjects",
        "dense_points" => "Dense points",
        "patches_total" => "Total patches",
        "patches_train" => "Train patches",
        "patches_test" => "Test patches",
        "patches_holdout" => "Holdout patches",
        "images" => "Images",
        "points" => "Points",
        "patches" => "Patches",
        other => other,
    }
}

/// `1234567` → `1,234,567`.
pub(super) fn int(n: impl Into<i128>) -> String {
    let n: i128 = n.into();
    let digits = n.unsigned_abs().to_string();
    let mut out = String::new();
    for (k, ch) in digits.chars().enumerate() {
        if k > 0 && (digits.len() - k).is_multiple_of(3) {
            out.push(',');
        }
        out.push(ch);
    }
    if n < 0 {
        format!("-{out}")
    } else {
        out
    }
}

fn signed(n: i64) -> String {
    if n > 0 {
        format!("+{}", int(n))
    } else {
        int(n)
    }
}

fn percent(r: Option<f64>) -> String {
    match r {
        Some(r) => format!("{:+.1} %", r * 100.0),
        None => "—".into(),
    }
}

fn bytes(n: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = n as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < UNITS.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{n} B")
    } else {
        format!("{v:.1} {}", UNITS[u])
    }
}

fn dist(s: &Summary, unit: &str) -> String {
    if s.count == 0 {
        return "—".into();
    }
    format!(
        "median {:.4}{unit}, p90 {:.4}{unit}, max {:.4}{unit}",
        s.median, s.p90, s.max
    )
}

fn short(id: &str) -> &str {
    &id[..id.len().min(12)]
}

impl VersionDiff {
    fn names(&self) -> (String, String) {
        let name = |label: &str, id: &str| {
            if label.is_empty() {
                short(id).to_string()
            } else {
                format!("{label} ({})", short(id))
            }
        };
        (
            name(&self.a.label, &self.a.id),
            name(&self.b.label, &self.b.id),
        )
    }

    /// The per-split counts in split order, leaving out splits empty in both versions.
    fn splits(&self) -> impl Iterator<Item = (&str, &Vec<CountRow>)> {
        ["train", "test", "holdout"].into_iter().filter_map(|s| {
            let rows = self.counts.splits.get(s)?;
            rows.iter().any(|r| r.a > 0 || r.b > 0).then_some((s, rows))
        })
    }

    fn relation_text(&self) -> String {
        let steps = self.lineage.path.len().saturating_sub(1);
        match self.lineage.relation {
            Relation::Same => "the same version".into(),
            Relation::AAncestorOfB => format!("B descends from A ({steps} step{})", plural(steps)),
            Relation::BAncestorOfA => format!("A descends from B ({steps} step{})", plural(steps)),
            Relation::Unrelated => "neither descends from the other".into(),
        }
    }

    fn generator_text(&self) -> String {
        let g = |s: &super::GeneratorSide| match &s.trained_on {
            Some(v) => format!("{} (trained on {})", s.name, short(v)),
            None => s.name.clone(),
        };
        format!(
            "{} → {}",
            g(&self.lineage.generator_a),
            g(&self.lineage.generator_b)
        )
    }

    fn subjects_line(&self) -> String {
        let s = &self.subjects;
        format!(
            "{} added, {} removed, {} changed, {} identical",
            s.added.len(),
            s.removed.len(),
            s.changed.len(),
            s.identical.len()
        )
    }

    fn points_line(&self) -> String {
        let p = &self.points;
        if p.subjects == 0 {
            return "no changed subject to compare".into();
        }
        let share = if p.persisted + p.lost > 0 {
            format!(
                " ({:.1} % of A's)",
                100.0 * p.persisted as f64 / (p.persisted + p.lost) as f64
            )
        } else {
            String::new()
        };
        format!(
            "{} persisted{share}, {} new, {} lost over {} subject{}; moved {}",
            int(p.persisted),
            int(p.new),
            int(p.lost),
            p.subjects,
            plural(p.subjects as usize),
            dist(&p.displacement_px, " px"),
        )
    }

    fn objects_line(&self) -> String {
        let o = &self.objects;
        let sum = |f: fn(&super::KindObjects) -> (u64, u64)| {
            o.by_kind
                .values()
                .map(f)
                .fold((0, 0), |(a, b), (x, y)| (a + x, b + y))
        };
        let (sh, shb) = sum(|k| (k.shared, k.shared_bytes));
        let (oa, oab) = sum(|k| (k.only_a, k.only_a_bytes));
        let (ob, obb) = sum(|k| (k.only_b, k.only_b_bytes));
        format!(
            "{sh} shared ({}), {oa} only in A ({}), {ob} only in B ({}); pushing B where A is sends {} object{} ({})",
            bytes(shb),
            bytes(oab),
            bytes(obb),
            o.push.objects,
            plural(o.push.objects as usize),
            bytes(o.push.bytes)
        )
    }

    fn pairs_line(&self) -> String {
        let p = &self.pairs;
        format!(
            "{} of {} still valid in B (lost: {} subject, {} point, {} view; {} changed match)",
            int(p.valid),
            int(p.total),
            int(p.lost_subject),
            int(p.lost_point),
            int(p.lost_view),
            int(p.changed_match)
        )
    }

    /// One screen: a line per section.
    pub fn to_stat(&self) -> String {
        let (a, b) = self.names();
        let patches = self
            .counts
            .table2
            .iter()
            .find(|r| r.metric == "patches_total");
        let mut out = String::new();
        let _ = writeln!(out, "A {a} → B {b}: {}", self.relation_text());
        let _ = writeln!(out, "generator  {}", self.generator_text());
        let _ = writeln!(out, "options    {} changed", self.lineage.options.len());
        let _ = writeln!(out, "subjects   {}", self.subjects_line());
        if let Some(r) = patches {
            let _ = writeln!(
                out,
                "patches    {} → {} ({}, {})",
                int(r.a),
                int(r.b),
                signed(r.delta),
                percent(r.relative)
            );
        }
        let _ = writeln!(out, "points     {}", self.points_line());
        let _ = writeln!(out, "objects    {}", self.objects_line());
        let _ = writeln!(out, "pairs      {}", self.pairs_line());
        out
    }

    /// The full readable report.
    pub fn to_text(&self) -> String {
        let mut out = self.to_stat();
        out.push_str("\nTable 2\n");
        table_text(&mut out, &self.counts.table2);
        for (split, rows) in self.splits() {
            let _ = writeln!(out, "\n{split}");
            table_text(&mut out, rows);
        }
        if !self.lineage.options.is_empty() {
            out.push_str("\nOptions\n");
            for c in &self.lineage.options {
                let _ = writeln!(out, "  {}: {} → {}", c.path, value(&c.a), value(&c.b));
            }
        }
        for (what, list) in [
            ("Added", &self.subjects.added),
            ("Removed", &self.subjects.removed),
        ] {
            if !list.is_empty() {
                let _ = writeln!(out, "\n{what} subjects");
                for s in list {
                    let _ = writeln!(
                        out,
                        "  {} ({}, {}): {} points, {} patches",
                        s.id,
                        s.status,
                        s.split,
                        int(s.points),
                        int(s.patches)
                    );
                }
            }
        }
        if !self.subjects.changed.is_empty() {
            out.push_str("\nChanged subjects\n");
            for c in &self.subjects.changed {
                let _ = writeln!(
                    out,
                    "  {} [{}]: points {}, patches {}",
                    c.id,
                    c.changes.join(", "),
                    signed(c.delta_points),
                    signed(c.delta_patches)
                );
                if c.a.status != c.b.status {
                    let _ = writeln!(
                        out,
                        "    status {} → {} ({})",
                        c.a.status,
                        c.b.status,
                        c.b.reason
                            .as_deref()
                            .or(c.a.reason.as_deref())
                            .unwrap_or("")
                    );
                }
                if let Some(p) = &c.points {
                    let _ = writeln!(
                        out,
                        "    points ({}): {} persisted, {} new, {} lost; moved {}",
                        p.method,
                        int(p.persisted),
                        int(p.new),
                        int(p.lost),
                        dist(&p.displacement, "")
                    );
                    if let Some(note) = &p.note {
                        let _ = writeln!(out, "    {note}");
                    }
                }
                if let Some(p) = &c.patches {
                    let _ = writeln!(
                        out,
                        "    patches: {} compared, centres moved {}",
                        int(p.compared),
                        dist(&p.centre_displacement_px, " px")
                    );
                }
            }
        }
        let _ = writeln!(
            out,
            "\nread: {} shards of A, {} of B{}",
            self.reads.shards_a,
            self.reads.shards_b,
            if self.reads.pixels {
                " (pixels too)"
            } else {
                " (metadata only)"
            }
        );
        out
    }

    /// A changelog section for release notes.
    pub fn to_markdown(&self) -> String {
        let (a, b) = self.names();
        let mut out = String::new();
        let _ = writeln!(out, "## {b}: changes since {a}\n");
        let _ = writeln!(
            out,
            "- Lineage: {}; generating descriptor {}.",
            self.relation_text(),
            self.generator_text()
        );
        let _ = writeln!(out, "- Subjects: {}.", self.subjects_line());
        let _ = writeln!(out, "- Points: {}.", self.points_line());
        let _ = writeln!(out, "- Verification pairs: {}.", self.pairs_line());
        let _ = writeln!(out, "- Objects: {}.\n", self.objects_line());
        out.push_str("### Table 2\n\n");
        table_markdown(&mut out, &self.counts.table2, &self.a.label, &self.b.label);
        for (split, rows) in self.splits() {
            let _ = writeln!(out, "\n### Split `{split}`\n");
            table_markdown(&mut out, rows, &self.a.label, &self.b.label);
        }
        if !self.lineage.options.is_empty() {
            out.push_str("\n### Options\n\n| option | A | B |\n|---|---|---|\n");
            for c in &self.lineage.options {
                let _ = writeln!(
                    out,
                    "| `{}` | `{}` | `{}` |",
                    c.path,
                    value(&c.a),
                    value(&c.b)
                );
            }
        }
        let list = |out: &mut String, title: &str, ids: Vec<&str>| {
            if !ids.is_empty() {
                let shown: Vec<String> = ids.iter().map(|i| format!("`{i}`")).collect();
                let _ = writeln!(out, "- {title} ({}): {}", ids.len(), shown.join(", "));
            }
        };
        out.push_str("\n### Subjects\n\n");
        list(
            &mut out,
            "Added",
            self.subjects.added.iter().map(|s| s.id.as_str()).collect(),
        );
        list(
            &mut out,
            "Removed",
            self.subjects
                .removed
                .iter()
                .map(|s| s.id.as_str())
                .collect(),
        );
        let _ = writeln!(out, "- Identical: {}", self.subjects.identical.len());
        if !self.subjects.changed.is_empty() {
            out.push_str("\n| subject | what changed | points Δ | patches Δ | persisted | new | lost | moved (median px) |\n|---|---|---:|---:|---:|---:|---:|---:|\n");
            for c in &self.subjects.changed {
                let (per, new, lost, moved) = match &c.points {
                    Some(p) => (
                        int(p.persisted),
                        int(p.new),
                        int(p.lost),
                        format!("{:.3}", p.displacement_px.median),
                    ),
                    None => ("—".into(), "—".into(), "—".into(), "—".into()),
                };
                let _ = writeln!(
                    out,
                    "| `{}` | {} | {} | {} | {per} | {new} | {lost} | {moved} |",
                    c.id,
                    c.changes.join(", "),
                    signed(c.delta_points),
                    signed(c.delta_patches)
                );
            }
        }
        out
    }
}

fn plural(n: usize) -> &'static str {
    if n == 1 {
        ""
    } else {
        "s"
    }
}

fn value(v: &Option<serde_json::Value>) -> String {
    v.as_ref().map_or("(absent)".into(), |v| v.to_string())
}

fn table_text(out: &mut String, rows: &[CountRow]) {
    for r in rows {
        let _ = writeln!(
            out,
            "  {:<22} {:>14} {:>14} {:>12} {:>9}",
            metric_name(&r.metric),
            int(r.a),
            int(r.b),
            signed(r.delta),
            percent(r.relative)
        );
    }
}

fn table_markdown(out: &mut String, rows: &[CountRow], a: &str, b: &str) {
    let head = |l: &str, side: &str| {
        if l.is_empty() {
            side.to_string()
        } else {
            l.to_string()
        }
    };
    let _ = writeln!(
        out,
        "| | {} | {} | Δ | Δ % |\n|---|---:|---:|---:|---:|",
        head(a, "A"),
        head(b, "B")
    );
    for r in rows {
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {} |",
            metric_name(&r.metric),
            int(r.a),
            int(r.b),
            signed(r.delta),
            percent(r.relative)
        );
    }
}

#[cfg(test)]
mod tests {
    use super::int;

    #[test]
    fn thousands() {
        assert_eq!(int(0), "0");
        assert_eq!(int(1234567), "1,234,567");
        assert_eq!(int(-1000), "-1,000");
        assert_eq!(int(999), "999");
    }
}
