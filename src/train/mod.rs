//! Training and evaluation: the recipe ([`config`]), a run's state and checkpoints
//! ([`state`]), its data ([`data`]), the training loop ([`run`]), test-time adaptation
//! ([`adapt`]) and the paper's evaluation protocol ([`eval`]).
//!
//! ```no_run
//! use furrow::train::{config::{Method, Preset, TrainConfig}, data, run, state::RunState};
//! let cfg = TrainConfig::preset(Preset::Smoke, Method::MamlPlusPlus);
//! let d = data::load("data/synth".as_ref(), &cfg, data::Need::Train, &|_, _| {})?;
//! let mut st = RunState::new(&cfg)?;
//! run::train(&mut st, &d, &run::RunFiles { dir: "runs/smoke".into() }, &mut run::Quiet)?;
//! # Ok::<(), furrow::Error>(())
//! ```

pub mod adapt;
pub mod compare;
pub mod config;
pub mod data;
pub mod dist;
pub mod eval;
pub mod run;
pub mod state;

pub use config::{Method, Preset, TaskReduction, TrainConfig};
pub use state::RunState;
