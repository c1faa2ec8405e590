//! [`EnvPool`]: EnvPool's asynchronous execution (Weng et al. 2022). Every environment lives on
//! a thread of its own; [`EnvPool::send`] hands actions to some of them and returns at once, and
//! [`EnvPool::recv`] waits for the first `n` to finish, in the order they finish. A batch smaller
//! than the pool keeps every environment busy: the learner acts on whichever finished first
//! instead of waiting for the slowest. Autoreset as [`VectorEnv`](crate::VectorEnv)'s:
//! `NEXT_STEP`, the step after an episode ended resets the environment and ignores its action.

use crate::env::{EnvConfig, ResetOptions, TissueScanEnv, parse_action};
use crate::error::EnvError;
use crate::observation::StepResult;
use std::sync::mpsc;

/// Most environments in one pool (or vector environment).
pub const MAX_ENVS: usize = 64;

/// What one environment of a vector step returned.
#[derive(Clone, Debug)]
pub struct VectorStep {
    /// The step's result; after an automatic reset, the reset's observation and info with reward
    /// 0 and neither flag set.
    pub result: StepResult,
    /// Whether the environment was reset on this step instead of stepped.
    pub reset: bool,
    /// Its episode's seed.
    pub episode_seed: u64,
}

/// What a worker is asked to do.
enum Command {
    Reset { seed: Option<u64>, options: ResetOptions },
    Step { action: [f32; 3], reset_seed: Option<u64> },
}

/// A worker's answer: its environment's index and what came of the command (a panic as its
/// message).
type Answer = (usize, Result<Result<VectorStep, EnvError>, String>);

/// Environments of one configuration, each stepped on its own thread as soon as it is sent an
/// action.
pub struct EnvPool {
    commands: Vec<mpsc::Sender<Command>>,
    answers: mpsc::Receiver<Answer>,
    workers: Vec<std::thread::JoinHandle<()>>,
    /// Per environment: a command sent whose answer `recv` has not returned.
    busy: Vec<bool>,
    /// Per environment: reset at least once.
    started: Vec<bool>,
    config: EnvConfig,
    /// The process that started the workers (a forked child has none of them).
    pid: u32,
}

impl EnvPool {
    /// A pool of `envs` (1 to [`MAX_ENVS`]), each moved to a thread of its own.
    pub fn new(envs: Vec<TissueScanEnv>) -> Result<Self, EnvError> {
        check_count(envs.len())?;
        let config = envs[0].config().clone();
        let (answer, answers) = mpsc::channel();
        let (mut commands, mut workers) = (Vec::new(), Vec::new());
        for (i, env) in envs.into_iter().enumerate() {
            let (command, inbox) = mpsc::channel();
            let answer = answer.clone();
            let worker = std::thread::Builder::new()
                .name(format!("tissue-scan-env-{i}"))
                .spawn(move || work(i, env, inbox, answer))
                .map_err(|e| EnvError::Failed(format!("starting environment {i}'s thread: {e}")))?;
            commands.push(command);
            workers.push(worker);
        }
        let n = commands.len();
        let (busy, started, pid) = (vec![false; n], vec![false; n], std::process::id());
        Ok(EnvPool { commands, answers, workers, busy, started, config, pid })
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.commands.len()
    }

    /// Always false: there is at least one environment.
    pub fn is_empty(&self) -> bool {
        self.commands.is_empty()
    }

    /// The configuration every environment shares.
    pub fn config(&self) -> &EnvConfig {
        &self.config
    }

    /// Environments sent a command whose answer has not been received.
    pub fn in_flight(&self) -> usize {
        self.busy.iter().filter(|b| **b).count()
    }

    /// Starts a reset of every environment, environment `i` with `seeds[i]` (`None`: each its
    /// own unseeded stream); their answers come from `recv`, as steps with `reset` set.
    pub fn reset(&mut self, seeds: Option<&[u64]>, options: &ResetOptions) -> Result<(), EnvError> {
        if self.in_flight() > 0 {
            return Err(EnvError::option("env_ids", "every environment must be received before a reset of all"));
        }
        let seeds = per_env(seeds, self.len(), "seeds")?;
        for (i, seed) in seeds.into_iter().enumerate() {
            self.command(i, Command::Reset { seed, options: options.clone() })?;
            self.started[i] = true;
        }
        Ok(())
    }

    /// Starts a step of each environment `env_ids[j]` towards `actions[j]` (a reset with
    /// `reset_seeds[j]` where its episode ended on its last step) and returns at once. Every
    /// id and action is checked before any environment moves: each id once, of an environment
    /// that has been reset and whose last answer was received.
    pub fn send(
        &mut self,
        env_ids: &[usize],
        actions: &[[f32; 3]],
        reset_seeds: Option<&[u64]>,
    ) -> Result<(), EnvError> {
        let invalid = |field, reason: String| EnvError::InvalidOption { field, reason };
        if actions.len() != env_ids.len() {
            return Err(invalid("actions", format!("{} actions for {} env_ids", actions.len(), env_ids.len())));
        }
        let reset_seeds = per_env(reset_seeds, env_ids.len(), "reset_seeds")?;
        let mut seen = vec![false; self.len()];
        for (&i, action) in env_ids.iter().zip(actions) {
            let reason = if i >= self.len() {
                format!("{i}: there are {} environments", self.len())
            } else if std::mem::replace(&mut seen[i], true) {
                format!("{i} twice")
            } else if !self.started[i] {
                return Err(EnvError::NotReset);
            } else if self.busy[i] {
                format!("{i} is still stepping: recv its result first")
            } else {
                if let Err(EnvError::InvalidAction(why)) = parse_action(action) {
                    return Err(invalid("actions", format!("environment {i}: {why}")));
                }
                continue;
            };
            return Err(invalid("env_ids", reason));
        }
        for (j, &i) in env_ids.iter().enumerate() {
            self.command(i, Command::Step { action: actions[j], reset_seed: reset_seeds[j] })?;
        }
        Ok(())
    }

    /// Waits for the first `n` answers (1 to the environments in flight), in the order the
    /// environments finished: each environment's index and its step. The first failure is
    /// returned once all `n` are in, so no environment stays marked as stepping.
    pub fn recv(&mut self, n: usize) -> Result<Vec<(usize, VectorStep)>, EnvError> {
        let in_flight = self.in_flight();
        if n == 0 || n > in_flight {
            return Err(EnvError::option("batch_size", format!("{n}, with {in_flight} environments stepping")));
        }
        let (mut steps, mut failure) = (Vec::with_capacity(n), None);
        for _ in 0..n {
            let (i, answer) =
                self.answers.recv().map_err(|_| EnvError::Failed("every environment thread has stopped".into()))?;
            self.busy[i] = false;
            match answer {
                Ok(Ok(step)) => steps.push((i, step)),
                Ok(Err(e)) => failure = failure.or(Some(e)),
                Err(panic) => failure = failure.or(Some(EnvError::Failed(format!("environment {i}: {panic}")))),
            }
        }
        failure.map_or(Ok(steps), Err)
    }

    fn command(&mut self, i: usize, command: Command) -> Result<(), EnvError> {
        self.commands[i]
            .send(command)
            .map_err(|_| EnvError::Failed(format!("environment {i}'s thread has stopped")))?;
        self.busy[i] = true;
        Ok(())
    }
}

impl Drop for EnvPool {
    /// Stops the workers (after the commands in flight) and frees the environments. In a forked
    /// child the workers are the parent's, never started here: nothing to join.
    fn drop(&mut self) {
        self.commands.clear();
        if std::process::id() != self.pid {
            std::mem::forget(std::mem::take(&mut self.workers));
            return;
        }
        for worker in self.workers.drain(..) {
            let _ = worker.join();
        }
    }
}

/// A worker: runs its environment's commands until the pool goes away.
fn work(i: usize, mut env: TissueScanEnv, inbox: mpsc::Receiver<Command>, answer: mpsc::Sender<Answer>) {
    let mut ended = false;
    for command in inbox {
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            let reset = |env: &mut TissueScanEnv, seed, options: &ResetOptions| {
                let (observation, info) = env.reset(seed, options)?;
                let result = StepResult { observation, reward: 0.0, terminated: false, truncated: false, info };
                Ok(VectorStep { result, reset: true, episode_seed: env.episode_seed()? })
            };
            let step = match command {
                Command::Reset { seed, options } => reset(&mut env, seed, &options),
                Command::Step { reset_seed, .. } if ended => reset(&mut env, reset_seed, &ResetOptions::default()),
                Command::Step { action, .. } => env
                    .step(&action)
                    .and_then(|result| Ok(VectorStep { result, reset: false, episode_seed: env.episode_seed()? })),
            };
            if let Ok(s) = &step {
                ended = s.result.terminated || s.result.truncated;
            }
            step
        }))
        .map_err(|panic| crate::error::panic_message(&*panic));
        if answer.send((i, outcome)).is_err() {
            return;
        }
    }
}

/// One optional seed per environment (or per environment sent an action), `n` of them.
pub(crate) fn per_env(seeds: Option<&[u64]>, n: usize, field: &'static str) -> Result<Vec<Option<u64>>, EnvError> {
    match seeds {
        None => Ok(vec![None; n]),
        Some(s) if s.len() == n => Ok(s.iter().copied().map(Some).collect()),
        Some(s) => Err(EnvError::InvalidOption {
            field,
            reason: format!("{} seeds for {n} environments (give one each, or none)", s.len()),
        }),
    }
}

/// Checks a requested number of environments.
pub fn check_count(n: usize) -> Result<(), EnvError> {
    if (1..=MAX_ENVS).contains(&n) {
        Ok(())
    } else {
        Err(EnvError::InvalidOption { field: "num_envs", reason: format!("{n}, expected 1 to {MAX_ENVS}") })
    }
}
