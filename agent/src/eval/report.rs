//! Evaluation reports: `report.json` (the job, aggregates with 95% confidence intervals, every
//! episode, what failed), `report.csv` (one row per episode) and `report.md` (a table), and the
//! merge of shard parts into the report of the whole job.

use super::part::{EpisodeRecord, Part, Shard};
use std::path::{Path, PathBuf};
use tissue_scan_core::rollout::EpisodesSummary;

/// A mean and its 95% confidence interval.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Estimate {
    /// Sample mean.
    pub mean: f64,
    /// Lower bound of the 95% interval.
    pub low: f64,
    /// Upper bound.
    pub high: f64,
}

impl Estimate {
    /// Mean of `xs` with Student's t interval (a point interval for fewer than two values).
    pub fn mean_of(xs: &[f64]) -> Estimate {
        let n = xs.len();
        let mean = xs.iter().sum::<f64>() / n.max(1) as f64;
        if n < 2 {
            return Estimate { mean, low: mean, high: mean };
        }
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        let half = t_975(n - 1) * (var / n as f64).sqrt();
        Estimate { mean, low: mean - half, high: mean + half }
    }

    /// Share of `successes` in `n` with Wilson's score interval.
    pub fn proportion(successes: usize, n: usize) -> Estimate {
        if n == 0 {
            return Estimate { mean: 0.0, low: 0.0, high: 0.0 };
        }
        let (p, n, z) = (successes as f64 / n as f64, n as f64, 1.959_963_984_540_054);
        let centre = (p + z * z / (2.0 * n)) / (1.0 + z * z / n);
        let half = z / (1.0 + z * z / n) * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt();
        Estimate { mean: p, low: (centre - half).max(0.0), high: (centre + half).min(1.0) }
    }

    /// Half the interval's width.
    pub fn half_width(&self) -> f64 {
        (self.high - self.low) / 2.0
    }
}

/// The 0.975 quantile of Student's t with `df` degrees of freedom (table to 30, then the
/// Cornish-Fisher expansion, within 1e-3 of the exact value).
fn t_975(df: usize) -> f64 {
    const TABLE: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
        2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::INFINITY,
        1..=30 => TABLE[df - 1],
        _ => {
            let d = df as f64;
            1.959_964 + 2.372 / d + 2.82 / (d * d)
        }
    }
}

/// Aggregates with 95% intervals.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Confidence {
    /// Score.
    pub score: Estimate,
    /// Coverage (percent).
    pub coverage: Estimate,
    /// Penalty.
    pub penalty: Estimate,
    /// Success rate (0-1, Wilson interval).
    pub success_rate: Estimate,
}

/// The report of a job or of one shard.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Report {
    /// The fields of `tissue-scan expert --json`.
    #[serde(flatten)]
    pub summary: EpisodesSummary,
    /// 95% confidence intervals.
    pub ci95: Confidence,
    /// The job, shards, episodes and failures.
    #[serde(flatten)]
    pub part: Part,
}

impl Report {
    /// Aggregates `part`.
    pub fn new(part: Part) -> Result<Report, String> {
        let config = part.job.env_config()?;
        let outcomes: Vec<_> = part.episodes.iter().map(EpisodeRecord::outcome).collect();
        let column = |f: fn(&EpisodeRecord) -> f64| part.episodes.iter().map(f).collect::<Vec<f64>>();
        let ci95 = Confidence {
            score: Estimate::mean_of(&column(|r| r.score)),
            coverage: Estimate::mean_of(&column(|r| r.coverage)),
            penalty: Estimate::mean_of(&column(|r| r.penalty)),
            success_rate: Estimate::proportion(part.episodes.iter().filter(|r| r.success).count(), part.episodes.len()),
        };
        Ok(Report { summary: EpisodesSummary::new(&config, &outcomes), ci95, part })
    }

    /// One line: policy, task, mean score with its interval, coverage, penalty, success.
    pub fn headline(&self) -> String {
        let (s, c) = (&self.summary, &self.ci95);
        if s.episodes == 0 {
            return format!("{}: {} {}: no episode finished", self.part.job.policy, s.task, s.tissue);
        }
        format!(
            "{}: {} {} {} episodes: score {:.2} ± {:.2} (95% CI), coverage {:.2}, penalty {:.2}, success {:.0}%",
            self.part.job.policy,
            s.task,
            s.tissue,
            s.episodes,
            s.mean_score,
            c.score.half_width(),
            s.mean_coverage,
            s.mean_penalty,
            s.success_rate * 100.0
        )
    }

    /// `report.json`, `report.csv`, `report.md` in `dir`.
    pub fn write(&self, dir: &Path) -> std::io::Result<()> {
        std::fs::create_dir_all(dir)?;
        let json = serde_json::to_string_pretty(self).map_err(std::io::Error::other)?;
        crate::files::atomic_write(&dir.join("report.json"), json.as_bytes())?;
        crate::files::atomic_write(&dir.join("report.csv"), self.csv().as_bytes())?;
        crate::files::atomic_write(&dir.join("report.md"), self.markdown().as_bytes())
    }

    /// One row per episode.
    pub fn csv(&self) -> String {
        let mut out =
            String::from("index,seed,tissue,coverage,penalty,score,steps,success,mean_e_mm,server,retried_on\n");
        for r in &self.part.episodes {
            let retried: Vec<&str> = r.retried.iter().map(|t| t.server.as_str()).collect();
            out += &format!(
                "{},{},{},{:.4},{:.4},{:.4},{},{},{:.4},{},{}\n",
                r.index,
                r.seed,
                r.tissue,
                r.coverage,
                r.penalty,
                r.score,
                r.steps,
                r.success,
                r.mean_e_mm,
                r.server,
                retried.join(";")
            );
        }
        out
    }

    /// The aggregates as a Markdown table, with the job and any failures below.
    pub fn markdown(&self) -> String {
        let (s, c, j) = (&self.summary, &self.ci95, &self.part.job);
        let ci = |e: &Estimate| format!("{:.2} [{:.2}, {:.2}]", e.mean, e.low, e.high);
        let mut out = format!(
            "| policy | task | tissue | episodes | score | coverage | penalty | success |\n\
             |---|---|---|---:|---:|---:|---:|---:|\n\
             | {} | {}{} | {} | {} | {} | {} | {} | {:.0}% [{:.0}, {:.0}] |\n\n",
            j.policy,
            s.task,
            if s.dynamic { " (dynamic)" } else { "" },
            s.tissue,
            s.episodes,
            ci(&c.score),
            ci(&c.coverage),
            ci(&c.penalty),
            100.0 * c.success_rate.mean,
            100.0 * c.success_rate.low,
            100.0 * c.success_rate.high,
        );
        out += &format!(
            "Means with 95% confidence intervals (Student's t; success: Wilson). Seeds {} + episode index, \
             {} px wrist images{}.\n",
            j.seed,
            j.image_size,
            match &j.execution {
                Some(e) => format!(", execution {e:?}"),
                None => String::new(),
            }
        );
        let retried = self.part.episodes.iter().filter(|r| !r.retried.is_empty()).count();
        if retried > 0 {
            out += &format!("\n{retried} episode(s) were retried after a server failed (see report.csv).\n");
        }
        for f in &self.part.server_failures {
            out += &format!("\nServer {}: {}\n", f.server, f.error);
        }
        if !self.part.missing.is_empty() {
            out += &format!("\nMissing episodes (no server left): {:?}\n", self.part.missing);
        }
        out
    }
}

/// Merges the parts in `parts` (folders or their `report.json`) into the whole job's report in
/// `out`, pictures included.
pub fn merge_into(parts: &[PathBuf], out: &Path) -> Result<Report, String> {
    let report = Report::new(merge(parts)?)?;
    report.write(out).map_err(|e| format!("{}: {e}", out.display()))?;
    for part in parts {
        let dir = if part.is_dir() { part.clone() } else { part.parent().unwrap_or(part).to_path_buf() };
        super::pictures::copy_all(&dir.join("pictures"), &out.join("pictures"))
            .map_err(|e| format!("{}: {e}", dir.join("pictures").display()))?;
    }
    Ok(report)
}

/// Reads the part in `path` (a `report.json`, or a folder holding one).
pub fn read_part(path: &Path) -> Result<Part, String> {
    let file = if path.is_dir() { path.join("report.json") } else { path.to_path_buf() };
    let text = std::fs::read_to_string(&file).map_err(|e| format!("{}: {e}", file.display()))?;
    serde_json::from_str(&text).map_err(|e| format!("{}: not an evaluation report: {e}", file.display()))
}

/// Merges the parts of one job into the whole job's part. Refuses parts of different jobs
/// (naming the first field that differs), shards of different counts, a shard given twice,
/// a missing shard and parts with unfinished episodes.
pub fn merge(paths: &[PathBuf]) -> Result<Part, String> {
    let parts: Vec<(String, Part)> =
        paths.iter().map(|p| read_part(p).map(|part| (p.display().to_string(), part))).collect::<Result<_, _>>()?;
    let Some((first_name, first)) = parts.first() else {
        return Err("no parts to merge".into());
    };
    let job_fields = |p: &Part| serde_json::to_value(&p.job).expect("job serialises");
    let reference = job_fields(first);
    let mut shards: Vec<Shard> = Vec::new();
    let mut merged = Part { shards: Vec::new(), episodes: Vec::new(), wall_seconds: 0.0, ..first.clone() };
    merged.server_failures.clear();
    for (name, part) in &parts {
        let fields = job_fields(part);
        if let Some((key, ours)) =
            reference.as_object().expect("object").iter().find(|(k, v)| fields.get(*k) != Some(*v))
        {
            return Err(format!(
                "{name} belongs to another job than {first_name}: `{key}` is {} there and {ours} here",
                fields.get(key).map_or("absent".into(), |v| v.to_string())
            ));
        }
        if !part.missing.is_empty() {
            return Err(format!("{name} is incomplete: episodes {:?} never finished; rerun that shard", part.missing));
        }
        for s in &part.shards {
            if s.count != first.shards[0].count {
                return Err(format!(
                    "{name} is shard {}/{}, but {first_name} is of {}",
                    s.index, s.count, first.shards[0].count
                ));
            }
            if shards.contains(s) {
                return Err(format!("shard {}/{} is given twice ({name})", s.index, s.count));
            }
            shards.push(*s);
        }
        merged.episodes.extend(part.episodes.iter().cloned());
        merged.server_failures.extend(part.server_failures.iter().cloned());
        merged.wall_seconds = merged.wall_seconds.max(part.wall_seconds);
    }
    let count = first.shards[0].count;
    if let Some(absent) = (0..count).find(|i| !shards.iter().any(|s| s.index == *i)) {
        return Err(format!("shard {absent}/{count} is missing"));
    }
    shards.sort_by_key(|s| s.index);
    merged.shards = shards;
    merged.episodes.sort_by_key(|r| r.index);
    let expected: Vec<usize> = (0..merged.job.episodes).collect();
    let got: Vec<usize> = merged.episodes.iter().map(|r| r.index).collect();
    if got != expected {
        return Err(format!("the parts hold episodes {got:?}, not each of 0..{} once", merged.job.episodes));
    }
    Ok(merged)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intervals_match_textbook_values() {
        // 1..=10: mean 5.5, s = 3.0277, t(9) = 2.262 -> half width 2.166.
        let xs: Vec<f64> = (1..=10).map(f64::from).collect();
        let e = Estimate::mean_of(&xs);
        assert!((e.mean - 5.5).abs() < 1e-12 && (e.half_width() - 2.1659).abs() < 1e-3, "{e:?}");
        // Large samples approach the normal quantile.
        assert!((t_975(1000) - 1.9623).abs() < 1e-3 && (t_975(31) - 2.0395).abs() < 1e-3);
        // Wilson: 8 of 10 -> [0.490, 0.943].
        let p = Estimate::proportion(8, 10);
        assert!((p.low - 0.4902).abs() < 1e-3 && (p.high - 0.9433).abs() < 1e-3, "{p:?}");
        assert!((Estimate::proportion(10, 10).high - 1.0).abs() < 1e-12);
        assert_eq!(Estimate::mean_of(&[3.0]), Estimate { mean: 3.0, low: 3.0, high: 3.0 });
    }
}
