//! The offline trainer of GRVLN-BERT.
//!
//! * [`data`] loads a split set (the project's benchmark by default, or real R2R files with a
//!   user's own feature store) and tokenizes its instructions once.
//! * [`rollout`] walks a batch of agents through the navigation graphs with the network in the
//!   loop (teacher forcing, sampling, greedy or replayed actions), recording what the losses need.
//! * [`imitation`] is the cross-entropy toward the expert action; [`ppo`] is PPO (or A2C) with
//!   GAE over the rewards of [`reward`].
//! * [`trainer`] runs the loop (AdamW, schedule, clipping from [`optim`]), evaluates with [`eval`],
//!   writes checkpoints through [`checkpoint`] and curves through [`curves`]; with `--threads N`
//!   it splits every batch over the workers of [`parallel`].

pub mod adamw;
pub mod average;
pub mod checkpoint;
pub mod compare;
pub mod config;
pub mod curves;
pub mod data;
pub mod error;
pub mod eval;
pub mod imitation;
pub mod inputs;
pub mod optim;
pub mod parallel;
pub mod ppo;
pub mod reward;
pub mod rollout;
pub mod trainer;

pub use config::{Algorithm, Feedback, Schedule, TrainConfig, TrainMode};
pub use error::{Result, TrainError};
