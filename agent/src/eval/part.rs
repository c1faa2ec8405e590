//! What identifies a job, and what its run produces, and what the report and merge read: the shard it covered, a
//! record per finished episode, the tries and servers that failed.

use super::policy::Execution;
use std::path::{Path, PathBuf};
use tissue_scan_core::{EnvConfig, TissueChoice};

/// What identifies an evaluation: parts of one job agree on all of it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Job {
    /// "expert", "still", or the training run folder.
    pub policy: String,
    /// Fingerprint of the checkpoint (its model file), for a trained policy.
    pub checkpoint: Option<String>,
    /// Which weights of a trained run ("best (step S, score X ...)" or "last (step S)").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights: Option<String>,
    /// How a trained policy executes its chunks.
    pub execution: Option<Execution>,
    /// contour or raster.
    pub task: String,
    /// Tissue name or "all".
    pub tissue: String,
    /// Shifted tissue.
    pub dynamic: bool,
    /// Wrist image side the environment renders.
    pub image_size: u32,
    /// Seed of episode 0 (episode i: seed + i).
    pub seed: u64,
    /// Episodes of the whole job.
    pub episodes: usize,
    /// Episode length (`None`: the task's, 100 contour / 150 raster).
    #[serde(default)]
    pub max_episode_steps: Option<u32>,
}

impl Job {
    /// The report folder of this job when none is given: `out/eval/POLICY-TASK-TISSUE`.
    pub fn default_out(&self) -> PathBuf {
        let policy = Path::new(&self.policy).file_name().map_or("policy".into(), |n| n.to_string_lossy());
        PathBuf::from("out/eval").join(format!("{policy}-{}-{}", self.task, self.tissue))
    }

    /// The environment every session of the job creates.
    pub fn env_config(&self) -> Result<EnvConfig, String> {
        let task = self.task.parse().map_err(|e| format!("invalid `task`: {e}"))?;
        let tissue: TissueChoice = self.tissue.parse().map_err(|e| format!("invalid `tissue`: {e}"))?;
        Ok(EnvConfig {
            task,
            tissue,
            dynamic: self.dynamic,
            image_size: self.image_size,
            max_episode_steps: self.max_episode_steps,
            ..EnvConfig::default()
        })
    }
}

/// Shard `index` of `count`: the episodes `i` with `i % count == index`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Shard {
    /// 0-based.
    pub index: usize,
    /// Shards of the job.
    pub count: usize,
}

impl Shard {
    /// The whole job.
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    /// Parses `I/N` (0 <= I < N).
    pub fn parse(text: &str) -> Result<Shard, String> {
        let bad = || format!("invalid `--shard` {text:?}: expected I/N with 0 <= I < N, e.g. 0/4");
        let (i, n) = text.split_once('/').ok_or_else(bad)?;
        let (index, count) = (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }

    /// The shard an orchestrator assigned this process: a Kubernetes Indexed Job
    /// (`JOB_COMPLETION_INDEX`, with the count in `JOB_COMPLETION_COUNT`) or a SLURM job array
    /// (`SLURM_ARRAY_TASK_ID` and `SLURM_ARRAY_TASK_COUNT`, ids from `SLURM_ARRAY_TASK_MIN`).
    pub fn from_env(get: impl Fn(&str) -> Option<String>) -> Result<Option<Shard>, String> {
        let pair = |id: &str, count: &str, min: Option<&str>| -> Result<Option<Shard>, String> {
            let Some(raw) = get(id) else { return Ok(None) };
            let number =
                |name: &str, v: String| v.trim().parse::<usize>().map_err(|_| format!("invalid `{name}` {v:?}"));
            let mut index = number(id, raw)?;
            if let Some(min) = min.and_then(|m| get(m).map(|v| (m, v))) {
                index = index.checked_sub(number(min.0, min.1)?).ok_or_else(|| format!("`{id}` below `{}`", min.0))?;
            }
            let count = get(count).ok_or_else(|| format!("`{id}` is set but `{count}` is not"))?;
            let count = number(count.as_str(), count.clone())?;
            Shard::parse(&format!("{index}/{count}")).map(Some).map_err(|e| format!("{e} (from `{id}`)"))
        };
        match pair("JOB_COMPLETION_INDEX", "JOB_COMPLETION_COUNT", None)? {
            Some(s) => Ok(Some(s)),
            None => pair("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_COUNT", Some("SLURM_ARRAY_TASK_MIN")),
        }
    }

    /// The shard `--shard I/N` names, else the one an orchestrator assigned (see
    /// [`Shard::from_env`]), else the whole job.
    pub fn resolve(flag: Option<&str>) -> Result<Shard, String> {
        match flag {
            Some(text) => Shard::parse(text),
            None => Ok(Shard::from_env(|k| std::env::var(k).ok())?.unwrap_or(Shard::WHOLE)),
        }
    }

    /// Where this shard's part of a job whose report goes to `out` is written: `out` itself for
    /// the whole job, `out/shard-I-of-N` for a shard.
    pub fn out(self, out: &Path) -> PathBuf {
        if self == Shard::WHOLE {
            out.to_path_buf()
        } else {
            out.join(format!("shard-{}-of-{}", self.index, self.count))
        }
    }

    /// The episode indices of this shard, in order.
    pub fn episodes(self, total: usize) -> Vec<usize> {
        (self.index..total).step_by(self.count).collect()
    }
}

/// One finished episode as the report lists it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeRecord {
    /// Episode index in the job.
    pub index: usize,
    /// Reset seed.
    pub seed: u64,
    /// Tissue of the episode.
    pub tissue: String,
    /// Final coverage (percent).
    pub coverage: f64,
    /// Final penalty.
    pub penalty: f64,
    /// Final score.
    pub score: f64,
    /// Steps.
    pub steps: u32,
    /// Coverage >= 90 and mean e < 5 mm.
    pub success: bool,
    /// Mean tip-to-surface distance (mm).
    pub mean_e_mm: f64,
    /// The server that ran it to the end.
    pub server: String,
    /// Earlier tries that a server failure cut short, in order.
    #[serde(default)]
    pub retried: Vec<FailedTry>,
}

impl EpisodeRecord {
    /// What the episode scored, without where it ran.
    pub fn outcome(&self) -> tissue_scan_core::rollout::Outcome {
        tissue_scan_core::rollout::Outcome {
            score: self.score,
            coverage: self.coverage,
            penalty: self.penalty,
            is_success: self.success,
            step: self.steps,
        }
    }

    /// The record without the fields that depend on where it ran (server, retries).
    pub fn placeless(&self) -> EpisodeRecord {
        EpisodeRecord { server: String::new(), retried: Vec::new(), ..self.clone() }
    }
}

/// A try of an episode that a server failure cut short.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FailedTry {
    /// The server it ran on.
    pub server: String,
    /// What went wrong.
    pub error: String,
}

/// A server given (or found behind a DNS name) that never took part, or dropped out.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ServerFailure {
    /// Its address.
    pub server: String,
    /// What went wrong.
    pub error: String,
}

/// What one run of [`run`] produced: the job, the shard, its episodes by index, and what failed.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Part {
    /// The job.
    pub job: Job,
    /// Shards covered (one for a run, all of them after a merge).
    pub shards: Vec<Shard>,
    /// Finished episodes, by index (`per_episode`: `episodes` is the count in a report).
    #[serde(rename = "per_episode")]
    pub episodes: Vec<EpisodeRecord>,
    /// Episodes of these shards that no server could finish.
    #[serde(default)]
    pub missing: Vec<usize>,
    /// Servers that could not be used or failed.
    #[serde(default)]
    pub server_failures: Vec<ServerFailure>,
    /// Wall time of the run(s), seconds.
    #[serde(default)]
    pub wall_seconds: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env<'a>(vars: &'a [(&str, &str)]) -> impl Fn(&str) -> Option<String> + 'a {
        move |k| vars.iter().find(|(n, _)| *n == k).map(|(_, v)| v.to_string())
    }

    #[test]
    fn shards_come_from_flags_and_orchestrators() {
        assert_eq!(Shard::parse("2/5"), Ok(Shard { index: 2, count: 5 }));
        for bad in ["5/5", "1/0", "-1/3", "a/b", "3"] {
            assert!(Shard::parse(bad).unwrap_err().contains("--shard"), "{bad}");
        }
        assert_eq!(Shard { index: 1, count: 3 }.episodes(8), vec![1, 4, 7]);
        let k8s = [("JOB_COMPLETION_INDEX", "3"), ("JOB_COMPLETION_COUNT", "4")];
        assert_eq!(Shard::from_env(env(&k8s)), Ok(Some(Shard { index: 3, count: 4 })));
        let slurm = [("SLURM_ARRAY_TASK_ID", "7"), ("SLURM_ARRAY_TASK_MIN", "5"), ("SLURM_ARRAY_TASK_COUNT", "3")];
        assert_eq!(Shard::from_env(env(&slurm)), Ok(Some(Shard { index: 2, count: 3 })));
        assert_eq!(Shard::from_env(env(&[])), Ok(None));
        let half = [("JOB_COMPLETION_INDEX", "0")];
        assert!(Shard::from_env(env(&half)).unwrap_err().contains("JOB_COMPLETION_COUNT"));
        let out = [("JOB_COMPLETION_INDEX", "4"), ("JOB_COMPLETION_COUNT", "4")];
        assert!(Shard::from_env(env(&out)).unwrap_err().contains("JOB_COMPLETION_INDEX"));
    }
}
