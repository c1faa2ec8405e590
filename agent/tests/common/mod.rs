//! What the agent's integration tests share: one in-process server per test binary and
//! per-process temporary folders, a small recorded dataset and a tiny network to train on it.

#![allow(dead_code)] // each test binary uses its own share of these

use mact::demos::collect::{CollectOptions, collect};
use mact::demos::dataset::Recording;
use mact::learn::config::TrainConfig;
use mact::learn::model::MactConfig;
use mact::learn::model::resnet::{NormKind, ResNetConfig};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use tissue_scan_server::server::{ServerConfig, serve};

/// One server for the whole test binary, on a thread of its own; its address.
pub fn server() -> &'static str {
    static ADDRESS: OnceLock<String> = OnceLock::new();
    ADDRESS.get_or_init(|| {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let config = ServerConfig::loopback(16);
            tokio::runtime::Runtime::new()
                .unwrap()
                .block_on(serve(config, std::future::pending(), |a| tx.send(a.to_string()).unwrap()))
                .unwrap();
        });
        rx.recv().unwrap()
    })
}

/// A fresh, empty (not yet created) folder under the system's temporary directory.
pub fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("mact-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// Steps per recorded episode.
pub const STEPS: u32 = 60;
/// Wrist image side of the recording.
pub const SIZE: u32 = 48;

/// Four raster episodes at 48 px, recorded once per test binary.
pub fn dataset() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = temp_dir("train-data").join("raster");
        let recording = Recording {
            task: "raster".into(),
            tissue: "liver".into(),
            dynamic: false,
            image_size: SIZE,
            episode_steps: STEPS,
            seed: 0,
            chunk: 0,
            action_noise: 0.0,
        };
        collect(
            &[server().to_string()],
            &dir,
            &CollectOptions { recording, episodes: 4, sessions: 2, progress: false },
        )
        .unwrap();
        dir
    })
}

/// A network small enough to train in seconds (T = 2, K = 3, 32 px).
pub fn tiny() -> MactConfig {
    MactConfig::new()
        .with_image_size(32)
        .with_history(2)
        .with_chunk(3)
        .with_d_model(32)
        .with_d_ff(64)
        .with_backbone(ResNetConfig::new(8).with_stages(3).with_norm(NormKind::Batch))
        .with_n_heads(4)
        .with_encoder_layers(2)
        .with_cvae_layers(1)
        .with_dropout(0.0)
}

/// Training the tiny network on [`dataset`] for `epochs`.
pub fn tiny_config(epochs: usize) -> TrainConfig {
    TrainConfig::new(tiny(), 16, vec![dataset().to_path_buf()], 0)
        .with_epochs(epochs)
        .with_lr(1e-3)
        .with_augment(0.0)
        .with_val_fraction(0.25)
}

struct Flatten(Vec<f32>);

impl burn::module::ModuleVisitor for Flatten {
    fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<burn::prelude::Tensor<D>>) {
        self.0.extend(param.val().into_data().convert::<f32>().try_to_vec::<f32>().unwrap());
    }
}

/// Every float parameter of `model`, in visiting order.
pub fn flatten<M: burn::module::Module>(model: &M) -> Vec<f32> {
    let mut f = Flatten(Vec::new());
    model.visit(&mut f);
    f.0
}
