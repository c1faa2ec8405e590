//! The rows and columns of the paper's Table I, with the paper's figures.

/// A column of Table I: a task and its demonstrations.
#[derive(Clone, Copy, Debug)]
pub struct Column {
    /// Folder and report name.
    pub key: &'static str,
    /// Header.
    pub label: &'static str,
    /// contour or raster.
    pub task: &'static str,
    /// Tissue name or "all".
    pub tissue: &'static str,
}

/// The paper's three simulated settings.
pub const COLUMNS: [Column; 3] = [
    Column { key: "contour_1", label: "Contour, 1 tissue", task: "contour", tissue: "liver" },
    Column { key: "raster_1", label: "Raster, 1 tissue", task: "raster", tissue: "liver" },
    Column { key: "raster_5", label: "Raster, 5 tissues", task: "raster", tissue: "all" },
];

/// Who acts in a row.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Actor {
    /// The scripted expert.
    Script,
    /// A policy that stays where it starts (our floor).
    Still,
    /// A trained network.
    Net {
        /// Frames of history.
        t: usize,
        /// Chunk length.
        k: usize,
        /// With the depth backbone.
        depth: bool,
        /// Executed with the temporal ensemble.
        te: bool,
        /// With the temporal positional embedding (the PosEmb ablation drops it).
        posemb: bool,
        /// Steps between memory frames (1: the paper's consecutive frames).
        stride: usize,
        /// The backbone trains through each window's current frame only (`--no-memory-grad`).
        untracked: bool,
        /// Demonstrations it trains on (0: the plan's).
        demos: usize,
        /// Trained keeping a moving average of its weights ([`RECIPE_EMA_DECAY`]), whose last
        /// weights its rows evaluate (the kept recipe's; the paper's rows train without one).
        averaged: bool,
    },
    /// The network of row `base` (its best weights) improved by interactive imitation
    /// ([`crate::dagger`]), or its fair control (`control`: the expert acts at every step, so the
    /// labels are scripted demonstrations, with the same rounds, frames and steps).
    Dagger {
        /// The network row it starts from (seed 0 of it).
        base: &'static str,
        /// Executed with the temporal ensemble.
        te: bool,
        /// The control (beta 1).
        control: bool,
    },
}

impl Actor {
    /// The network row a DAgger actor starts from.
    pub fn base(&self) -> Option<&'static Row> {
        match *self {
            Actor::Dagger { base, .. } => Some(row(base)),
            _ => None,
        }
    }
}

/// A row of the table: one training seed of it (see [`ROWS`]).
#[derive(Clone, Copy, Debug)]
pub struct Row {
    /// Report name (`_seedN` after the family's key for seed N > 0).
    pub key: &'static str,
    /// Method as the paper names it.
    pub method: &'static str,
    /// Who acts.
    pub actor: Actor,
    /// The paper's Table I figures per column (None: not in Table I).
    pub paper: [Option<f64>; 3],
    /// Training seeds the table shows the mean of (1: one network per cell).
    pub seeds: u64,
    /// This row's training seed (0 for the row the table shows; the others are its siblings).
    pub seed: u64,
}

/// A row's defaults: one seed, seed 0.
const ROW: Row = Row { key: "", method: "", actor: Actor::Still, paper: [None; 3], seeds: 1, seed: 0 };

impl Row {
    /// The training run a network row evaluates (the TE row shares the depth row's network).
    pub fn run_key(&self) -> Option<String> {
        match self.actor {
            Actor::Net { t, k, depth, posemb, stride, untracked, demos, .. } => Some(format!(
                "{}_t{t}_k{k}{}{}{}{}{}{}",
                if t == 1 { "act" } else { "mact" },
                if stride > 1 { format!("_s{stride}") } else { String::new() },
                if untracked { "_u" } else { "" },
                if depth { "_depth" } else { "" },
                if posemb { "" } else { "_noposemb" },
                if demos > 0 { format!("_d{demos}") } else { String::new() },
                if self.seed > 0 { format!("_seed{}", self.seed) } else { String::new() },
            )),
            _ => None,
        }
    }

    /// The key of the row the table shows for this one (its seed 0).
    pub fn family(&self) -> &'static str {
        let suffix = format!("_seed{}", self.seed);
        if self.seed == 0 { self.key } else { self.key.strip_suffix(&suffix).unwrap_or(self.key) }
    }

    /// The demonstrations of its own it trains on (None: the plan's).
    pub fn demos(&self) -> Option<usize> {
        match self.actor {
            Actor::Net { demos, .. } if demos > 0 => Some(demos),
            _ => None,
        }
    }

    /// The network a DAgger row starts from (its base row's run key).
    pub fn base_key(&self) -> Option<String> {
        self.actor.base()?.run_key()
    }

    /// The DAgger run of a DAgger row (the TE row shares its row's).
    pub fn dagger_key(&self) -> Option<String> {
        match self.actor {
            Actor::Dagger { control, .. } => {
                Some(format!("{}_dagger{}", self.base_key()?, if control { "_control" } else { "" }))
            }
            _ => None,
        }
    }
}

/// A network of the paper's recipe: `t` consecutive frames, chunk `k`, `depth`, executed with the
/// temporal ensemble where `te`.
pub const fn net(t: usize, k: usize, depth: bool, te: bool) -> Actor {
    Actor::Net { t, k, depth, te, posemb: true, stride: 1, untracked: false, demos: 0, averaged: false }
}

/// The kept recipe's network: `t` frames `stride` steps apart, memory frames untracked, on
/// [`RECIPE_DEMOS`] demonstrations, with a moving average of its weights.
const fn recipe(t: usize, stride: usize, te: bool) -> Actor {
    Actor::Net {
        t,
        k: 5,
        depth: false,
        te,
        posemb: true,
        stride,
        untracked: t > 1,
        demos: RECIPE_DEMOS,
        averaged: true,
    }
}

/// The kept recipe's demonstrations per setting.
pub const RECIPE_DEMOS: usize = 400;

/// The kept recipe's moving-average decay: with it the validation scores rise to the end of the
/// budget, where constant weights swing 26-38 points between checkpoints (docs/agent.md).
pub const RECIPE_EMA_DECAY: f64 = 0.999;

/// Every row, seed 0 of each in the table's order, then each further seed of the rows trained
/// with several (`NAME_seed1`, ..., all seed 1s before any seed 2).
pub static ROWS: std::sync::LazyLock<Vec<Row>> = std::sync::LazyLock::new(|| {
    let most = TABLE.iter().map(|r| r.seeds).max().unwrap_or(1);
    let mut rows = TABLE.to_vec();
    for seed in 1..most {
        for r in TABLE.iter().filter(|r| r.seeds > seed) {
            let key: &'static str = Box::leak(format!("{}_seed{seed}", r.key).into_boxed_str());
            rows.push(Row { key, seed, ..*r });
        }
    }
    rows
});

/// The row (any seed of it) named `key`, a key the tables themselves name (a user's keys are
/// checked against [`ROWS`] first).
pub fn row(key: &str) -> &'static Row {
    ROWS.iter().find(|r| r.key == key).unwrap_or_else(|| panic!("no row named {key}"))
}

/// Table I's rows (and MACT T=5 with the temporal ensemble, not in the paper: the same network
/// as the row above it), then ACT with K = 20 (the paper's real-world table), the PosEmb
/// ablation, the kept recipe's rows (ACT, its span-5 twin and the span-17 memory, the MACT ones
/// each with a TE row sharing its network), our still floor, and interactive imitation (DAgger,
/// its own table). The rows compared (ACT, MACT T = 5, T = 15, the recipe's) train 3 seeds.
const TABLE: [Row; 25] = [
    Row { key: "script", method: "Script", actor: Actor::Script, paper: [Some(95.9), Some(88.1), Some(85.2)], ..ROW },
    Row {
        key: "act_t1_k5",
        method: "ACT",
        actor: net(1, 5, false, false),
        paper: [Some(53.1), Some(28.1), Some(15.6)],
        seeds: 3,
        ..ROW
    },
    Row {
        key: "mact_t5_k5",
        method: "MACT",
        actor: net(5, 5, false, false),
        paper: [Some(71.2), Some(33.1), Some(25.9)],
        seeds: 3,
        ..ROW
    },
    Row {
        key: "mact_t5_k5_te",
        method: "MACT (ours: + TE)",
        actor: net(5, 5, false, true),
        paper: [None; 3],
        seeds: 3,
        ..ROW
    },
    Row {
        key: "mact_t15_k5",
        method: "MACT*",
        actor: net(15, 5, false, false),
        paper: [Some(71.5), Some(46.8), Some(58.5)],
        seeds: 3,
        ..ROW
    },
    Row {
        key: "mact_t30_k5",
        method: "MACT",
        actor: net(30, 5, false, false),
        paper: [Some(69.7), Some(62.9), Some(52.3)],
        ..ROW
    },
    Row {
        key: "mact_t15_k5_depth",
        method: "MACT",
        actor: net(15, 5, true, false),
        paper: [Some(85.9), Some(55.6), Some(60.5)],
        ..ROW
    },
    Row {
        key: "mact_t15_k5_depth_te",
        method: "MACT",
        actor: net(15, 5, true, true),
        paper: [Some(72.6), Some(41.7), Some(66.3)],
        ..ROW
    },
    Row {
        key: "mact_t15_k30_depth_te",
        method: "MACT",
        actor: net(15, 30, true, true),
        paper: [Some(80.6), Some(56.4), Some(57.6)],
        ..ROW
    },
    Row {
        key: "act_t1_k20",
        method: "ACT (K = 20, real-world table)",
        actor: net(1, 20, false, false),
        paper: [None; 3],
        ..ROW
    },
    Row {
        key: "mact_t15_k5_noposemb",
        method: "MACT* without temporal PosEmb",
        actor: Actor::Net {
            t: 15,
            k: 5,
            depth: false,
            te: false,
            posemb: false,
            stride: 1,
            untracked: false,
            demos: 0,
            averaged: false,
        },
        paper: [None; 3],
        ..ROW
    },
    Row {
        key: "act_t1_k5_d400",
        method: "ACT, 400 demonstrations (recipe)",
        actor: recipe(1, 1, false),
        paper: [None; 3],
        seeds: 3,
        ..ROW
    },
    Row {
        key: "mact_t5_k5_u_d400",
        method: "MACT T = 5, untracked memory, 400 demonstrations (recipe)",
        actor: recipe(5, 1, false),
        paper: [None; 3],
        seeds: 3,
        ..ROW
    },
    Row {
        key: "mact_t5_k5_u_d400_te",
        method: "MACT T = 5, untracked, 400 demonstrations (recipe, + TE)",
        actor: recipe(5, 1, true),
        paper: [None; 3],
        seeds: 3,
        ..ROW
    },
    Row {
        key: "mact_t5_k5_s4_u_d400",
        method: "MACT T = 5 every 4 steps (span 17), untracked memory, 400 demonstrations (recipe)",
        actor: recipe(5, 4, false),
        paper: [None; 3],
        seeds: 3,
        ..ROW
    },
    Row {
        key: "mact_t5_k5_s4_u_d400_te",
        method: "MACT T = 5 every 4 steps (span 17), untracked, 400 demonstrations (recipe, + TE)",
        actor: recipe(5, 4, true),
        paper: [None; 3],
        seeds: 3,
        ..ROW
    },
    Row { key: "still", method: "Stay still (floor)", actor: Actor::Still, paper: [None; 3], ..ROW },
    Row {
        key: "act_t1_k5_dagger",
        method: "ACT + DAgger",
        actor: dagger("act_t1_k5", false, false),
        paper: [None; 3],
        ..ROW
    },
    Row {
        key: "act_t1_k5_dagger_te",
        method: "ACT + DAgger (+ TE)",
        actor: dagger("act_t1_k5", true, false),
        paper: [None; 3],
        ..ROW
    },
    Row {
        key: "mact_t5_k5_dagger",
        method: "MACT T = 5 + DAgger",
        actor: dagger("mact_t5_k5", false, false),
        paper: [None; 3],
        ..ROW
    },
    Row {
        key: "mact_t5_k5_dagger_te",
        method: "MACT T = 5 + DAgger (+ TE)",
        actor: dagger("mact_t5_k5", true, false),
        paper: [None; 3],
        ..ROW
    },
    Row {
        key: "mact_t5_k5_dagger_control",
        method: "MACT T = 5 + as many scripted labels (DAgger's control)",
        actor: dagger("mact_t5_k5", false, true),
        paper: [None; 3],
        ..ROW
    },
    Row {
        key: "mact_t5_k5_dagger_control_te",
        method: "MACT T = 5 + as many scripted labels (+ TE)",
        actor: dagger("mact_t5_k5", true, true),
        paper: [None; 3],
        ..ROW
    },
    Row {
        key: "mact_t5_k5_s4_u_d400_dagger",
        method: "MACT T = 5 every 4 steps, untracked, 400 demonstrations (recipe) + DAgger",
        actor: dagger("mact_t5_k5_s4_u_d400", false, false),
        paper: [None; 3],
        ..ROW
    },
    Row {
        key: "mact_t5_k5_s4_u_d400_dagger_te",
        method: "MACT T = 5 every 4 steps, untracked, 400 demonstrations (recipe) + DAgger (+ TE)",
        actor: dagger("mact_t5_k5_s4_u_d400", true, false),
        paper: [None; 3],
        ..ROW
    },
];

const fn dagger(base: &'static str, te: bool, control: bool) -> Actor {
    Actor::Dagger { base, te, control }
}
