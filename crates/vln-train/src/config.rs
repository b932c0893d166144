//! Training hyper-parameters, saved with every checkpoint (`training.json`).

use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

/// What the loss is made of.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrainMode {
    /// Imitation learning only.
    Il,
    /// Reinforcement learning only.
    Rl,
    /// `L = L_RL + lambda_IL * L_IL` (the seed's eq. 15).
    IlRl,
}

impl std::str::FromStr for TrainMode {
    type Err = TrainError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "il" => Ok(TrainMode::Il),
            "rl" => Ok(TrainMode::Rl),
            "il+rl" | "il-rl" => Ok(TrainMode::IlRl),
            other => Err(TrainError::Config(format!(
                "mode: expected il, rl or il+rl, got {other:?}"
            ))),
        }
    }
}

impl TrainMode {
    /// Whether the imitation loss is part of the objective.
    pub fn uses_il(self) -> bool {
        matches!(self, TrainMode::Il | TrainMode::IlRl)
    }

    /// Whether the reinforcement loss is part of the objective.
    pub fn uses_rl(self) -> bool {
        matches!(self, TrainMode::Rl | TrainMode::IlRl)
    }

    /// `il`, `rl` or `il+rl`.
    pub fn name(self) -> &'static str {
        match self {
            TrainMode::Il => "il",
            TrainMode::Rl => "rl",
            TrainMode::IlRl => "il+rl",
        }
    }
}

/// The reinforcement-learning algorithm.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    /// Proximal policy optimisation: clipped surrogate over several epochs per batch.
    Ppo,
    /// Advantage actor-critic: one unclipped policy-gradient update per batch.
    A2c,
}

impl std::str::FromStr for Algorithm {
    type Err = TrainError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "ppo" => Ok(Algorithm::Ppo),
            "a2c" => Ok(Algorithm::A2c),
            other => Err(TrainError::Config(format!(
                "rl-algorithm: expected ppo or a2c, got {other:?}"
            ))),
        }
    }
}

/// Which action the agent takes during the imitation rollout (the label is always the expert's).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Feedback {
    /// Teacher forcing: the agent follows the expert.
    Teacher,
    /// Student forcing: the agent samples its own action; the label is the expert's next hop
    /// from wherever it is.
    Sample,
    /// Alternate: teacher forcing on even iterations, sampling on odd ones.
    Mixed,
}

impl std::str::FromStr for Feedback {
    type Err = TrainError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "teacher" => Ok(Feedback::Teacher),
            "sample" => Ok(Feedback::Sample),
            "mixed" => Ok(Feedback::Mixed),
            other => Err(TrainError::Config(format!(
                "il-feedback: expected teacher, sample or mixed, got {other:?}"
            ))),
        }
    }
}

/// Learning-rate schedule over the iterations, after a linear warm-up.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Schedule {
    /// Constant after warm-up.
    Constant,
    /// Linear decay to 10% of the peak.
    Linear,
    /// Cosine decay to 10% of the peak.
    Cosine,
}

impl std::str::FromStr for Schedule {
    type Err = TrainError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "constant" => Ok(Schedule::Constant),
            "linear" => Ok(Schedule::Linear),
            "cosine" => Ok(Schedule::Cosine),
            other => Err(TrainError::Config(format!(
                "schedule: expected constant, linear or cosine, got {other:?}"
            ))),
        }
    }
}

/// Every training setting.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// IL, RL or both.
    pub mode: TrainMode,
    /// PPO or A2C for the RL part.
    pub algorithm: Algorithm,
    /// Imitation rollout feedback.
    pub il_feedback: Feedback,
    /// Weight of the imitation loss in `il+rl` mode.
    pub il_lambda: f64,
    /// Optimiser updates (iterations; one batch of episodes each).
    pub iterations: usize,
    /// Episodes per batch.
    pub batch_size: usize,
    /// Peak learning rate.
    pub learning_rate: f64,
    /// Warm-up iterations (linear from 0).
    pub warmup: usize,
    /// Schedule after warm-up.
    pub schedule: Schedule,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Clip the global gradient norm to this (0: no clipping).
    pub grad_clip: f64,
    /// Most actions per episode (moves and STOP); an agent still walking then is stopped.
    pub max_steps: usize,
    /// Dropout on the visual part of candidate features, drawn from the trainer's seeded RNG.
    pub feature_dropout: f64,
    /// Environment dropout (EnvDrop): visual channels dropped for a whole episode, the same
    /// mask at every step, drawn from the trainer's seeded RNG (0: off).
    #[serde(default)]
    pub env_dropout: f64,
    /// Environment shift: a per-episode N(0, sigma^2) offset of every visual channel, added
    /// before the dropouts and clamped at zero (a house with another decor); 0: off.
    #[serde(default)]
    pub env_shift: f64,
    /// Also apply the model's own hidden/attention dropout (candle's unseeded RNG: training
    /// is then no longer bit-for-bit reproducible).
    pub model_dropout: bool,
    /// Seed of episode order, feature dropout, sampling and initialisation.
    pub seed: u64,
    /// Share of the training episodes used (the data-scarcity ablation), taken by path; of
    /// the first of `train_files` only.
    pub train_fraction: f64,
    /// The R2R files trained on, by split name (`R2R_<name>.json` of the data folder): the
    /// first is the main training file, the others (e.g. `train_aug`) are pooled as
    /// augmented data and mixed in at `aug_ratio`.
    #[serde(default = "default_train_files")]
    pub train_files: Vec<String>,
    /// Share of every batch drawn from the augmented files (the files after the first):
    /// `round(batch_size * aug_ratio)` episodes of each batch, the rest from the first file.
    /// Ignored with a single training file.
    #[serde(default = "default_aug_ratio")]
    pub aug_ratio: f64,
    /// Discount factor of the RL returns.
    pub gamma: f64,
    /// GAE lambda.
    pub gae_lambda: f64,
    /// PPO clip range epsilon.
    pub ppo_clip: f64,
    /// PPO epochs over each collected batch.
    pub ppo_epochs: usize,
    /// Weight of the critic's squared error.
    pub value_coef: f64,
    /// Weight of the entropy bonus.
    pub entropy_coef: f64,
    /// Add nDTW shaping to the reward.
    pub ndtw_reward: bool,
    /// Critic warm-up (`--critic-warmup`): the first this many iterations of an RL run train
    /// the critic alone, on detached states with the policy frozen, at `critic_lr`; the
    /// learning-rate schedule (warm-up and decay) then runs over the remaining iterations.
    /// A fresh critic on top of a trained policy otherwise steers the first updates with
    /// meaningless advantages.
    #[serde(default)]
    pub critic_warmup: usize,
    /// Learning rate of the critic warm-up iterations (0: the schedule's peak).
    #[serde(default)]
    pub critic_lr: f64,
    /// Data-parallel workers (`--threads`): each batch is split into this many shards, walked
    /// and differentiated side by side, their gradients summed in shard order. Runs are
    /// reproducible bit for bit for a given number; 1 is the sequential loop.
    #[serde(default = "default_threads")]
    pub threads: usize,
    /// The split whose SPL picks the best checkpoint (`val_seen`, or a held-out split of
    /// training-scan paths such as R2R's `val_train_seen`); never `val_unseen`, which is
    /// evaluated once, for the picked checkpoint, at the end of the run.
    #[serde(default = "default_selection_split")]
    pub selection_split: String,
    /// Evaluate (and maybe keep the best checkpoint) every this many iterations (0: only at
    /// the end).
    pub eval_every: usize,
    /// Evaluate on at most this many episodes per split during training (0: all).
    pub eval_episodes: usize,
}

fn default_train_files() -> Vec<String> {
    vec!["train".to_string()]
}

fn default_selection_split() -> String {
    "val_seen".to_string()
}

fn default_threads() -> usize {
    1
}

fn default_aug_ratio() -> f64 {
    0.5
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            mode: TrainMode::Il,
            algorithm: Algorithm::Ppo,
            il_feedback: Feedback::Mixed,
            il_lambda: 0.2,
            iterations: 1000,
            batch_size: 32,
            learning_rate: 3e-4,
            warmup: 50,
            schedule: Schedule::Cosine,
            weight_decay: 0.01,
            grad_clip: 5.0,
            max_steps: 15,
            feature_dropout: 0.4,
            env_dropout: 0.0,
            env_shift: 0.0,
            model_dropout: false,
            seed: 0,
            train_fraction: 1.0,
            train_files: default_train_files(),
            aug_ratio: default_aug_ratio(),
            gamma: 0.9,
            gae_lambda: 0.95,
            ppo_clip: 0.2,
            ppo_epochs: 2,
            value_coef: 0.5,
            entropy_coef: 0.01,
            critic_warmup: 0,
            critic_lr: 0.0,
            ndtw_reward: false,
            threads: default_threads(),
            selection_split: default_selection_split(),
            eval_every: 200,
            eval_episodes: 300,
        }
    }
}

impl TrainConfig {
    /// Checks the settings, naming the one at fault.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(TrainError::Config(m));
        if self.batch_size == 0 {
            return bad("batch-size: expected a positive number, got 0".into());
        }
        if self.max_steps == 0 {
            return bad("max-steps: expected a positive number, got 0".into());
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return bad(format!(
                "learning-rate: expected a positive number, got {}",
                self.learning_rate
            ));
        }
        if !(0.0..1.0).contains(&self.feature_dropout) {
            return bad(format!(
                "feature-dropout: expected a probability in [0, 1), got {}",
                self.feature_dropout
            ));
        }
        if !(0.0..1.0).contains(&self.env_dropout) {
            return bad(format!(
                "env-dropout: expected a probability in [0, 1), got {}",
                self.env_dropout
            ));
        }
        if !(self.env_shift.is_finite() && self.env_shift >= 0.0) {
            return bad(format!(
                "env-shift: expected a standard deviation >= 0, got {}",
                self.env_shift
            ));
        }
        if !(self.train_fraction > 0.0 && self.train_fraction <= 1.0) {
            return bad(format!(
                "train-fraction: expected a share in (0, 1], got {}",
                self.train_fraction
            ));
        }
        if self.train_files.is_empty() || self.train_files.iter().any(|f| f.trim().is_empty()) {
            return bad(format!(
                "train-files: expected split names such as train,train_aug, got {:?}",
                self.train_files
            ));
        }
        for (i, f) in self.train_files.iter().enumerate() {
            if self.train_files[..i].contains(f) {
                return bad(format!("train-files: {f:?} is named twice"));
            }
        }
        if !(0.0..=1.0).contains(&self.aug_ratio) {
            return bad(format!(
                "aug-ratio: expected a share in [0, 1], got {}",
                self.aug_ratio
            ));
        }
        for (name, v) in [("gamma", self.gamma), ("gae-lambda", self.gae_lambda)] {
            if !(0.0..=1.0).contains(&v) {
                return bad(format!("{name}: expected a number in [0, 1], got {v}"));
            }
        }
        if !(self.ppo_clip > 0.0 && self.ppo_clip < 1.0) {
            return bad(format!(
                "ppo-clip: expected a number in (0, 1), got {}",
                self.ppo_clip
            ));
        }
        if self.selection_split == "val_unseen" || self.selection_split.trim().is_empty() {
            return bad(format!(
                "selection-split: {:?} cannot pick the checkpoint; use val_seen (or a held-out \
                 split of training-scan paths): val_unseen is evaluated only for the picked \
                 checkpoint, so its figure is not biased by the choice",
                self.selection_split
            ));
        }
        if self.threads == 0 {
            return bad("threads: expected a positive number, got 0".into());
        }
        if self.critic_warmup > 0 && !self.mode.uses_rl() {
            return bad(format!(
                "critic-warmup: {} iterations need an RL mode (--mode rl or il+rl); imitation \
                 alone has no critic",
                self.critic_warmup
            ));
        }
        if self.critic_warmup >= self.iterations && self.critic_warmup > 0 {
            return bad(format!(
                "critic-warmup: expected fewer than the {} iterations, got {}",
                self.iterations, self.critic_warmup
            ));
        }
        if self.ppo_epochs == 0 {
            return bad("ppo-epochs: expected a positive number, got 0".into());
        }
        for (name, v) in [
            ("il-lambda", self.il_lambda),
            ("value-coef", self.value_coef),
            ("entropy-coef", self.entropy_coef),
            ("weight-decay", self.weight_decay),
            ("grad-clip", self.grad_clip),
            ("critic-lr", self.critic_lr),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(format!("{name}: expected a non-negative number, got {v}"));
            }
        }
        Ok(())
    }

    /// Whether the iteration (0-based) is one of the critic warm-up's: the critic alone learns.
    pub fn critic_warming(&self, iteration: usize) -> bool {
        self.mode.uses_rl() && iteration < self.critic_warmup
    }

    /// How many episodes of each batch come from the main training file and how many from the
    /// augmented files: `(batch_size - a, a)` with `a = round(batch_size * aug_ratio)` when
    /// there are augmented files, else `(batch_size, 0)`.
    pub fn batch_split(&self) -> (usize, usize) {
        if self.train_files.len() < 2 {
            return (self.batch_size, 0);
        }
        let aug = ((self.batch_size as f64) * self.aug_ratio).round() as usize;
        let aug = aug.min(self.batch_size);
        (self.batch_size - aug, aug)
    }

    /// The learning rate at an iteration (0-based): linear warm-up, then the schedule down to
    /// 10% of the peak at the last iteration.
    ///
    /// With a critic warm-up, its iterations run at `critic_lr` and the schedule starts after
    /// them.
    pub fn learning_rate_at(&self, iteration: usize) -> f64 {
        let peak = self.learning_rate;
        if self.critic_warming(iteration) {
            return if self.critic_lr > 0.0 {
                self.critic_lr
            } else {
                peak
            };
        }
        let iteration = iteration - self.critic_warmup;
        let iterations = self.iterations.saturating_sub(self.critic_warmup);
        if iteration < self.warmup {
            return peak * (iteration + 1) as f64 / self.warmup as f64;
        }
        let span = iterations.saturating_sub(self.warmup).max(1) as f64;
        let progress = ((iteration - self.warmup) as f64 / span).min(1.0);
        let floor = 0.1 * peak;
        match self.schedule {
            Schedule::Constant => peak,
            Schedule::Linear => peak - (peak - floor) * progress,
            Schedule::Cosine => {
                floor + (peak - floor) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batches_split_by_the_aug_ratio() {
        let files = |f: &[&str]| f.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let cfg = |batch_size, f: &[&str], aug_ratio| TrainConfig {
            batch_size,
            train_files: files(f),
            aug_ratio,
            ..TrainConfig::default()
        };
        assert_eq!(cfg(8, &["train"], 0.5).batch_split(), (8, 0));
        assert_eq!(cfg(8, &["train", "train_aug"], 0.5).batch_split(), (4, 4));
        assert_eq!(cfg(8, &["train", "train_aug"], 0.0).batch_split(), (8, 0));
        assert_eq!(cfg(8, &["train", "train_aug"], 1.0).batch_split(), (0, 8));
        assert_eq!(
            cfg(32, &["train", "train_aug"], 0.75).batch_split(),
            (8, 24)
        );
        // 7 * 0.5 = 3.5 rounds away from zero
        assert_eq!(cfg(7, &["train", "train_aug"], 0.5).batch_split(), (3, 4));
        // serde default for a training.json written before the fields existed
        let mut v = serde_json::to_value(TrainConfig::default()).unwrap();
        let m = v.as_object_mut().unwrap();
        m.remove("train_files");
        m.remove("aug_ratio");
        m.remove("threads");
        m.remove("selection_split");
        let back: TrainConfig = serde_json::from_value(v).unwrap();
        assert_eq!(back, TrainConfig::default());
    }

    #[test]
    fn schedule_warms_up_then_decays_to_a_tenth() {
        let cfg = TrainConfig {
            iterations: 110,
            warmup: 10,
            learning_rate: 1.0,
            schedule: Schedule::Linear,
            ..TrainConfig::default()
        };
        assert!((cfg.learning_rate_at(0) - 0.1).abs() < 1e-12);
        assert!((cfg.learning_rate_at(9) - 1.0).abs() < 1e-12);
        assert!((cfg.learning_rate_at(10) - 1.0).abs() < 1e-12);
        // Half way through the decay: 1 - 0.9 * 0.5.
        assert!((cfg.learning_rate_at(60) - 0.55).abs() < 1e-12);
        assert!((cfg.learning_rate_at(110) - 0.1).abs() < 1e-12);
        let cos = TrainConfig {
            schedule: Schedule::Cosine,
            ..cfg.clone()
        };
        assert!((cos.learning_rate_at(60) - 0.55).abs() < 1e-12);
        assert!((cos.learning_rate_at(110) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn invalid_settings_name_the_field() {
        let cfg = TrainConfig {
            feature_dropout: 1.0,
            ..TrainConfig::default()
        };
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("feature-dropout"), "{e}");
        let cfg = TrainConfig {
            env_dropout: -0.1,
            ..TrainConfig::default()
        };
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("env-dropout"), "{e}");
        let cfg = TrainConfig {
            env_shift: f64::NAN,
            ..TrainConfig::default()
        };
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("env-shift"), "{e}");
        let cfg = TrainConfig {
            selection_split: "val_unseen".into(),
            ..TrainConfig::default()
        };
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("selection-split"), "{e}");
        for (files, ratio, field) in [
            (vec![], 0.5, "train-files"),
            (vec!["train", "train"], 0.5, "train-files"),
            (vec!["train", "train_aug"], 1.5, "aug-ratio"),
        ] {
            let cfg = TrainConfig {
                train_files: files.into_iter().map(String::from).collect(),
                aug_ratio: ratio,
                ..TrainConfig::default()
            };
            let e = cfg.validate().unwrap_err().to_string();
            assert!(e.contains(field), "{e}");
        }
        assert!("il+rl".parse::<TrainMode>().unwrap() == TrainMode::IlRl);
        assert!("xx".parse::<TrainMode>().is_err());
    }
}
