//! `metrics.csv`, a run's training log, one row every few steps and at each epoch's end. This
//! module is its one reader and writer: columns are found by their names in the header, so a
//! reordered file reads the same and a missing column is an error that names it, never a
//! silent wrong number.

use super::{RunError, run_error};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The columns, in the order they are written; then one `val_mm_k{k}` per chunk step k.
pub const COLUMNS: [&str; 7] = ["epoch", "step", "seconds", "train_l1", "train_kl", "val_l1", "rollout_score"];

/// The header of a run with chunks of `chunk` steps.
pub fn header(chunk: usize) -> String {
    let per_k = (0..chunk).map(|k| format!(",{PER_K}{k}")).collect::<String>();
    COLUMNS.join(",") + &per_k
}

/// Prefix of the per-chunk-step validation columns.
const PER_K: &str = "val_mm_k";

/// One row of `metrics.csv`.
#[derive(Clone, Debug, PartialEq)]
pub struct MetricsRow {
    /// Epochs done, with the fraction of the current one.
    pub epoch: f64,
    /// Optimizer steps done.
    pub step: u64,
    /// Training seconds so far (all sessions of the run).
    pub seconds: f64,
    /// Mean training L1 since the previous row.
    pub train_l1: f64,
    /// Mean KL since the previous row.
    pub train_kl: f64,
    /// Validation L1 (z = 0), on the rows that close an epoch or the run.
    pub val_l1: Option<f64>,
    /// Mean score of the validation rollouts, on the rows where they ran.
    pub rollout_score: Option<f64>,
    /// Validation L1 (z = 0) of each chunk step k, in millimetres of tip position (k = 0 is what
    /// first-action execution acts on); empty where `val_l1` is.
    pub val_mm: Vec<f64>,
}

impl MetricsRow {
    fn line(&self, chunk: usize) -> String {
        let val = self.val_l1.map_or(String::new(), |v| format!("{v:.6}"));
        let score = self.rollout_score.map_or(String::new(), |v| format!("{v:.3}"));
        let per_k: String = (0..chunk).map(|k| self.val_mm.get(k).map_or(",".into(), |v| format!(",{v:.4}"))).collect();
        format!(
            "{:.3},{},{:.1},{:.6},{:.6},{val},{score}{per_k}",
            self.epoch, self.step, self.seconds, self.train_l1, self.train_kl
        )
    }
}

/// Appends rows to a run's `metrics.csv`, each flushed as written.
pub struct MetricsWriter {
    path: PathBuf,
    file: std::fs::File,
    chunk: usize,
}

impl MetricsWriter {
    /// A new file with the header (of a run with `chunk`-step chunks), or (`append`) the
    /// existing one continued. An existing file in another column layout is rewritten in this
    /// one first (its rows read by name).
    pub fn open(path: &Path, append: bool, chunk: usize) -> Result<Self, RunError> {
        let current = header(chunk);
        if append && path.exists() {
            let text = std::fs::read_to_string(path).map_err(|e| run_error(path, e))?;
            if text.lines().next() != Some(current.as_str()) {
                let rows = parse(path, &text)?;
                let mut out = current.clone() + "\n";
                out.extend(rows.iter().map(|r| r.line(chunk) + "\n"));
                crate::files::atomic_write(path, out.as_bytes()).map_err(|e| run_error(path, e))?;
            }
        } else {
            crate::files::atomic_write(path, (current + "\n").as_bytes()).map_err(|e| run_error(path, e))?;
        }
        let file = std::fs::OpenOptions::new().append(true).open(path).map_err(|e| run_error(path, e))?;
        Ok(MetricsWriter { path: path.to_path_buf(), file, chunk })
    }

    /// Appends `row`.
    pub fn write(&mut self, row: &MetricsRow) -> Result<(), RunError> {
        writeln!(self.file, "{}", row.line(self.chunk)).map_err(|e| run_error(&self.path, e))
    }
}

/// Every row of the `metrics.csv` at `path`.
pub fn read(path: &Path) -> Result<Vec<MetricsRow>, RunError> {
    let text = std::fs::read_to_string(path).map_err(|e| run_error(path, e))?;
    parse(path, &text)
}

fn parse(path: &Path, text: &str) -> Result<Vec<MetricsRow>, RunError> {
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').map(str::trim).collect();
    let find = |name: &str| header.iter().position(|h| *h == name);
    let required = |name: &str| {
        find(name).ok_or_else(|| run_error(path, format!("no column `{name}` (header: {})", header.join(","))))
    };
    let (epoch, step, seconds, l1, kl) =
        (required("epoch")?, required("step")?, required("seconds")?, required("train_l1")?, required("train_kl")?);
    let (val, score) = (find("val_l1"), find("rollout_score"));
    let per_k: Vec<usize> = (0..).map_while(|k| find(&format!("{PER_K}{k}"))).collect();
    let mut rows = Vec::new();
    for (i, line) in lines.enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let cells: Vec<&str> = line.split(',').map(str::trim).collect();
        let number = |column: usize| -> Result<f64, RunError> {
            let cell = cells.get(column).copied().unwrap_or("");
            cell.parse()
                .map_err(|_| run_error(path, format!("line {}: `{}` is {cell:?}, not a number", i + 2, header[column])))
        };
        let optional = |column: Option<usize>| match column.and_then(|c| cells.get(c)).filter(|c| !c.is_empty()) {
            Some(_) => number(column.expect("found")).map(Some),
            None => Ok(None),
        };
        let (val_l1, rollout_score) = (optional(val)?, optional(score)?);
        let val_mm = per_k.iter().map(|&c| optional(Some(c))).collect::<Result<Option<Vec<f64>>, _>>()?;
        rows.push(MetricsRow {
            epoch: number(epoch)?,
            step: number(step)? as u64,
            seconds: number(seconds)?,
            train_l1: number(l1)?,
            train_kl: number(kl)?,
            val_l1,
            rollout_score,
            val_mm: val_mm.unwrap_or_default(),
        });
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("mact-metrics-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir.join("metrics.csv")
    }

    fn row(step: u64, val_l1: Option<f64>) -> MetricsRow {
        let rollout_score = val_l1.map(|v| 100.0 * v - 20.0);
        MetricsRow {
            epoch: step as f64 / 10.0,
            step,
            seconds: step as f64,
            train_l1: 0.5,
            train_kl: 0.25,
            val_l1,
            rollout_score,
            val_mm: if val_l1.is_some() { vec![0.5, 1.25] } else { vec![] },
        }
    }

    #[test]
    fn rows_read_back_as_written_and_appending_continues_the_file() {
        let path = temp("roundtrip");
        let mut w = MetricsWriter::open(&path, false, 2).unwrap();
        w.write(&row(50, None)).unwrap();
        w.write(&row(100, Some(0.125))).unwrap();
        drop(w);
        MetricsWriter::open(&path, true, 2).unwrap().write(&row(150, None)).unwrap();
        assert_eq!(read(&path).unwrap(), vec![row(50, None), row(100, Some(0.125)), row(150, None)]);
    }

    #[test]
    fn columns_are_found_by_name_and_a_renamed_one_is_named_in_the_error() {
        let path = temp("renamed");
        // Reordered columns: the reader follows the header.
        std::fs::write(
            &path,
            "step,val_mm_k1,rollout_score,train_kl,train_l1,val_l1,seconds,val_mm_k0,epoch\n100,1.25,-7.5,0.25,0.5,0.125,100.0,0.5,10.0\n",
        )
        .unwrap();
        assert_eq!(read(&path).unwrap(), vec![row(100, Some(0.125))]);
        // A file from before rollout validation reads with no scores.
        std::fs::write(&path, "epoch,step,seconds,train_l1,train_kl,val_l1\n10.0,100,100.0,0.5,0.25,0.125\n").unwrap();
        assert_eq!(
            read(&path).unwrap(),
            vec![MetricsRow { rollout_score: None, val_mm: vec![], ..row(100, Some(0.125)) }]
        );
        // A renamed column: an error naming the column it looked for, not a wrong number.
        std::fs::write(&path, "epoch,step,seconds,l1,train_kl,val_l1\n10.0,100,100.0,0.5,0.25,\n").unwrap();
        let error = read(&path).unwrap_err().to_string();
        assert!(error.contains("`train_l1`") && error.contains("metrics.csv"), "{error}");
        // Appending to a file of another layout rewrites it in this one, values kept.
        std::fs::write(&path, "step,epoch,seconds,train_l1,train_kl\n100,10.0,100.0,0.5,0.25\n").unwrap();
        MetricsWriter::open(&path, true, 2).unwrap().write(&row(150, Some(0.125))).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.starts_with(&header(2)), "{text}");
        assert_eq!(read(&path).unwrap(), vec![row(100, None), row(150, Some(0.125))]);
        // A cell that is not a number names its column and line.
        std::fs::write(&path, "epoch,step,seconds,train_l1,train_kl,val_l1\n1.0,10,1.0,abc,0.2,\n").unwrap();
        let error = read(&path).unwrap_err().to_string();
        assert!(error.contains("line 2") && error.contains("`train_l1`"), "{error}");
    }
}
