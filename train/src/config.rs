//! Typed training configs (TOML): unknown keys and bad values are refused with the key's name.

use std::path::Path;

use anyhow::{bail, Context, Result};
use contractive_deq::model::ClassifierConfig;
use contractive_deq::optim::schedule::Schedule;
use contractive_deq::optim::OptimizerConfig;
use serde::{Deserialize, Serialize};

/// Which data set to train on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Dataset {
    /// MNIST (or Fashion-MNIST) IDX files.
    Mnist,
    /// CIFAR-10 (binary batches or an image folder).
    Cifar10,
}

impl Dataset {
    /// The name of its cache folder.
    pub fn name(&self) -> &'static str {
        match self {
            Dataset::Mnist => "mnist",
            Dataset::Cifar10 => "cifar10",
        }
    }
}

/// The data section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// The data set.
    pub dataset: Dataset,
    /// Resize images to this side length (bilinear) before anything else; none keeps them.
    #[serde(default)]
    pub resize: Option<usize>,
    /// Per-channel mean on [0, 1] pixels.
    pub mean: Vec<f32>,
    /// Per-channel standard deviation.
    pub std: Vec<f32>,
    /// Random horizontal flips and reflection-padded crops while training.
    #[serde(default)]
    pub augment: bool,
    /// Use only the first N training images (quick runs); none uses all.
    #[serde(default)]
    pub train_limit: Option<usize>,
    /// Use only the first N test images; none uses all.
    #[serde(default)]
    pub test_limit: Option<usize>,
    /// Hold out N training images (seeded by `seed`, stratified by class) as the validation
    /// set that chooses the `best` checkpoint; none chooses it on the test set.
    #[serde(default)]
    pub validation: Option<usize>,
    /// Class names in label order, instead of those the data gives (image-folder names,
    /// CIFAR-10's `batches.meta.txt`, MNIST's digits); stored in checkpoints, used by
    /// `predict` and the plots.
    #[serde(default)]
    pub classes: Option<Vec<String>>,
}

/// The training-loop section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoopConfig {
    /// Number of epochs.
    pub epochs: usize,
    /// Images per batch.
    pub batch_size: usize,
    /// Clip gradients to this global L2 norm; none disables clipping.
    #[serde(default)]
    pub grad_clip: Option<f64>,
    /// Also write the `last` checkpoint every this many steps inside an epoch (0: only at
    /// the end of each epoch).
    #[serde(default)]
    pub checkpoint_every: usize,
    /// Keep an exponential moving average of the weights with this decay (for example
    /// 0.999), evaluated each epoch and checkpointed as `best-ema`; none keeps no average.
    #[serde(default)]
    pub ema: Option<f64>,
    /// The share of a batch's adjoint solves allowed to stop above their tolerance before
    /// the step is refused as an error (their count is reported either way).
    #[serde(default = "default_max_unconverged_adjoint")]
    pub max_unconverged_adjoint: f64,
    /// Start each training image's equilibrium solve from its equilibrium of the previous
    /// epoch (zero on the first visit), kept in `last/` for an exact resume. The solution and
    /// the certified rule do not depend on the start; iterations and the a-priori bound do.
    #[serde(default)]
    pub warm_start: bool,
}

/// 1%: a gradient with a few samples' adjoint slightly off still trains; more is a defect.
pub fn default_max_unconverged_adjoint() -> f64 {
    0.01
}

/// Checks `train.max_unconverged_adjoint` is a share in [0, 1].
pub fn check_max_unconverged_adjoint(v: f64) -> Result<()> {
    if !(0.0..=1.0).contains(&v) {
        bail!("invalid value for `train.max_unconverged_adjoint`: {v} must be a share in [0, 1]");
    }
    Ok(())
}

/// A whole training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// The one seed of the run: initialization, data order, augmentation, dropout.
    pub seed: u64,
    /// Data.
    pub data: DataConfig,
    /// The model.
    pub model: ClassifierConfig,
    /// The loop.
    #[serde(rename = "train")]
    pub train: LoopConfig,
    /// The optimizer.
    pub optimizer: OptimizerConfig,
    /// The learning-rate schedule.
    #[serde(default)]
    pub schedule: Schedule,
}

/// A TOML error on one line, the reason first: `REASON (FILE, line L, column C)`.
pub fn toml_error(origin: &str, text: &str, e: &toml::de::Error) -> anyhow::Error {
    let reason = e.message().trim().replace('\n', " ");
    match e.span().and_then(|sp| text.get(..sp.start)) {
        Some(before) => {
            let line = before.matches('\n').count() + 1;
            let column = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
            anyhow::anyhow!("{reason} ({origin}, line {line}, column {column})")
        }
        None => anyhow::anyhow!("{reason} ({origin})"),
    }
}

/// A validation error on one line, the reason first: `REASON (FILE)`.
pub fn invalid(origin: &str, e: anyhow::Error) -> anyhow::Error {
    anyhow::anyhow!("{} ({origin})", format!("{e:#}").replace('\n', " "))
}

/// Keys that configs written by earlier versions hold and that mean nothing now:
/// `model.fast_kernels` and `model.deq.fast_kernels` chose the CPU kernels, which the
/// default backend still does (the backend is a run-time choice, not saved).
/// Returns whether there were any.
fn drop_legacy_keys(table: &mut toml::Table) -> bool {
    let mut dropped = false;
    if let Some(toml::Value::Table(model)) = table.get_mut("model") {
        dropped |= model.remove("fast_kernels").is_some();
        if let Some(toml::Value::Table(deq)) = model.get_mut("deq") {
            dropped |= deq.remove("fast_kernels").is_some();
        }
    }
    dropped
}

impl TrainConfig {
    /// Parses and validates TOML text; `origin` names the file in messages.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self> {
        let err = |e: toml::de::Error| toml_error(origin, text, &e);
        let cfg: TrainConfig = match toml::from_str(text) {
            Ok(cfg) => cfg,
            Err(e) => {
                // A config of an earlier version parses once its legacy keys are dropped;
                // any other error is reported as the parser gave it (with its line).
                let mut table: toml::Table = match toml::from_str(text) {
                    Ok(t) => t,
                    Err(_) => return Err(err(e)),
                };
                if !drop_legacy_keys(&mut table) {
                    return Err(err(e));
                }
                TrainConfig::deserialize(toml::Value::Table(table)).map_err(err)?
            }
        };
        cfg.validate().map_err(|e| invalid(origin, e))?;
        Ok(cfg)
    }

    /// The config with `key=value` overrides applied (`model.deq.param.rho=0.5`,
    /// `model.deq.solver.method="anderson"`; a value that is not TOML is taken as a string),
    /// typed and validated like the file: an unknown key or a bad value is an error naming
    /// the override.
    pub fn with_overrides(&self, sets: &[String]) -> Result<Self> {
        with_overrides(self, sets, Self::from_toml)
    }

    /// Reads a config file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read config {}", path.display()))?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// Checks every value that types alone cannot.
    pub fn validate(&self) -> Result<()> {
        self.model.validate()?;
        self.optimizer.validate()?;
        self.schedule.validate()?;
        if self.train.epochs == 0 {
            bail!("invalid value for `train.epochs`: must be at least 1");
        }
        if self.train.batch_size == 0 {
            bail!("invalid value for `train.batch_size`: must be at least 1");
        }
        for (field, v) in [
            ("data.train_limit", self.data.train_limit),
            ("data.test_limit", self.data.test_limit),
            ("data.validation", self.data.validation),
        ] {
            if v == Some(0) {
                bail!("invalid value for `{field}`: 0 images (leave it out to use all)");
            }
        }
        if let (Some(v), Some(t)) = (self.data.validation, self.data.train_limit) {
            if v >= t {
                bail!("invalid value for `data.validation`: {v} images of data.train_limit = {t} would leave none to train on");
            }
        }
        if let Some(names) = &self.data.classes {
            if names.len() != self.model.classes {
                bail!(
                    "invalid value for `data.classes`: {} names for model.classes = {}",
                    names.len(),
                    self.model.classes
                );
            }
        }
        if let Some(d) = self.train.ema {
            if !(d > 0.0 && d < 1.0) {
                bail!("invalid value for `train.ema`: {d} must be in (0, 1)");
            }
        }
        if let Some(c) = self.train.grad_clip {
            if !(c > 0.0) {
                bail!("invalid value for `train.grad_clip`: {c} must be positive");
            }
        }
        check_max_unconverged_adjoint(self.train.max_unconverged_adjoint)?;
        let ch = self.model.in_channels;
        if self.data.mean.len() != ch || self.data.std.len() != ch {
            bail!(
                "invalid value for `data.mean`/`data.std`: {} and {} values for model.in_channels = {ch}",
                self.data.mean.len(),
                self.data.std.len()
            );
        }
        if self.data.std.iter().any(|s| !(*s > 0.0)) {
            bail!(
                "invalid value for `data.std`: {:?} must be positive",
                self.data.std
            );
        }
        if let Some(r) = self.data.resize {
            if r != self.model.image_size {
                bail!(
                    "invalid value for `data.resize`: {r} differs from model.image_size = {}",
                    self.model.image_size
                );
            }
        }
        Ok(())
    }

    /// The config as TOML text.
    pub fn to_toml(&self) -> Result<String> {
        Ok(toml::to_string_pretty(self)?)
    }
}

/// `--set KEY=VALUE` overrides of any config type `C`: each is applied to the config's TOML
/// tree (a value that is not TOML is taken as a string), then the text is parsed as `C`
/// (an unknown key or a bad value is an error naming the override, in one line), and the
/// result of all of them is validated by `parse` (the type's `from_toml`).
pub fn with_overrides<C>(
    cfg: &C,
    sets: &[String],
    parse: impl Fn(&str, &str) -> Result<C>,
) -> Result<C>
where
    C: Clone + Serialize + serde::de::DeserializeOwned,
{
    if sets.is_empty() {
        return Ok(cfg.clone());
    }
    let mut root = toml::Value::try_from(cfg)?;
    for set in sets {
        let (key, raw) = set
            .split_once('=')
            .ok_or_else(|| anyhow::anyhow!("--set {set}: expected KEY=VALUE"))?;
        let value = match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
            // More than the one value (a newline and a table after it): not one override.
            Ok(t) if t.len() != 1 => bail!(
                "--set {set:?}: the value must be one TOML value (it also holds {})",
                t.keys()
                    .filter(|k| *k != "v")
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            Ok(mut t) => t.remove("v").expect("parsed"),
            Err(_) if raw.contains('\n') => {
                bail!("--set {set:?}: a value spanning lines must be one TOML value")
            }
            Err(_) => toml::Value::String(raw.to_string()),
        };
        let path: Vec<&str> = key.trim().split('.').collect();
        if path.iter().any(|p| p.is_empty()) {
            bail!("--set {set}: empty key component");
        }
        let mut node = &mut root;
        for part in &path[..path.len() - 1] {
            let table = node
                .as_table_mut()
                .ok_or_else(|| anyhow::anyhow!("--set {set}: `{part}` is not a table"))?;
            node = table
                .entry(part.to_string())
                .or_insert_with(|| toml::Value::Table(Default::default()));
        }
        node.as_table_mut()
            .ok_or_else(|| anyhow::anyhow!("--set {set}: the parent of the key is not a table"))?
            .insert(path[path.len() - 1].to_string(), value);
        let text = toml::to_string(&root)?;
        // One line: the parser's excerpt of the generated text would point nowhere useful.
        toml::from_str::<C>(&text).map_err(|e| {
            let msg = e.to_string();
            let last = msg
                .lines()
                .rev()
                .find(|l| !l.trim().is_empty())
                .unwrap_or("");
            anyhow::anyhow!("--set {set}: {}", last.trim())
        })?;
    }
    // Validated once all are applied: one override may make room for the next (a smaller
    // `data.validation` before a smaller `data.train_limit`, in either order).
    let label = format!("--set {}", sets.join(" --set "));
    parse(&toml::to_string(&root)?, &label)
}
