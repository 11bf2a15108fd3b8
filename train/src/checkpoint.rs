//! Checkpoints: a folder with the weights and the optimizer state (safetensors), the resolved
//! config (TOML) and the run's state (JSON: epoch, step, history). Written atomically: into a
//! temporary folder that is then renamed over the old one.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use contractive_deq::model::ImplicitClassifier;
use serde::{Deserialize, Serialize};

use crate::config::TrainConfig;

/// One epoch's record in `metrics.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    /// 1-based epoch.
    pub epoch: usize,
    /// Mean training loss.
    pub train_loss: f64,
    /// Training accuracy (fraction).
    pub train_accuracy: f64,
    /// Validation loss (when the run holds out a validation set).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validation_loss: Option<f64>,
    /// Validation accuracy (fraction).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validation_accuracy: Option<f64>,
    /// Validation accuracy of the weight average (when the run keeps one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ema_validation_accuracy: Option<f64>,
    /// Test accuracy of the weight average.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ema_test_accuracy: Option<f64>,
    /// Test loss.
    pub test_loss: f64,
    /// Test accuracy (fraction).
    pub test_accuracy: f64,
    /// Learning rate at the epoch's last step.
    pub lr: f64,
    /// Seconds of this epoch's training.
    pub epoch_seconds: f64,
    /// Seconds since the run began (training and evaluation, summed over resumes).
    pub elapsed_seconds: f64,
    /// Mean forward solver iterations in training.
    pub train_mean_steps: f64,
    /// Fraction of training samples whose equilibrium converged.
    pub train_converged: f64,
    /// Mean forward solver iterations on the test set.
    pub test_mean_steps: f64,
    /// Fraction of test samples whose equilibrium converged.
    pub test_converged: f64,
    /// Training images per second.
    pub train_images_per_s: f64,
    /// Fraction of training samples solved again by the fallback method.
    #[serde(default)]
    pub train_fallbacks: f64,
    /// Mean adjoint iterations in training (0 for the direct gradient).
    #[serde(default)]
    pub train_adjoint_steps: f64,
    /// Fraction of training samples whose adjoint solve stopped above its tolerance.
    #[serde(default)]
    pub train_adjoint_unconverged: f64,
    /// The largest proven relative error bound of the certified adjoint in training (in
    /// its norm ||r^-T u||; the gradient's error bound): none for the other gradients.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub train_adjoint_error_bound: Option<f64>,
    /// The largest a-priori bound theta^k on the relative adjoint error of the Jacobian-free
    /// or phantom gradient in training (from the certificate alone; exact arithmetic): none
    /// for the other gradients.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub train_adjoint_apriori_bound: Option<f64>,
    /// Fraction of training samples that kept the parameterization's weaker certificate
    /// (searched certificates).
    #[serde(default)]
    pub train_weaker_certificates: f64,
}

/// The run state saved beside the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// Completed epochs.
    pub epoch: usize,
    /// Next batch of epoch `epoch` (0 when it has not started).
    pub batch: usize,
    /// Optimizer steps taken.
    pub step: u64,
    /// Best selection accuracy so far: on the validation set when the run has one, else on
    /// the test set.
    pub best_accuracy: f64,
    /// The epoch (1-based) of `best_accuracy`; 0 before the first.
    #[serde(default)]
    pub best_epoch: usize,
    /// Best selection accuracy of the weight average, and its epoch.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub best_ema: Option<(f64, usize)>,
    /// Seconds spent so far.
    pub elapsed_seconds: f64,
    /// Records of the completed epochs.
    pub history: Vec<EpochRecord>,
    /// Running sums of the epoch in progress (for mid-epoch checkpoints).
    pub partial: Option<PartialEpoch>,
    /// Trainable parameters.
    pub parameters: usize,
    /// Class names, index = label.
    #[serde(default)]
    pub classes: Vec<String>,
}

/// Sums of an epoch in progress.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PartialEpoch {
    /// Sum of batch losses times batch sizes.
    pub loss_sum: f64,
    /// Correct predictions.
    pub correct: usize,
    /// Labelled examples scored (images, or a graph's training nodes).
    pub seen: usize,
    /// Equilibria solved (one per image, one per graph); 0 in checkpoints written before
    /// the field, where it was `seen`.
    #[serde(default)]
    pub solves: usize,
    /// Items the model processed (images, or every node of the graph); 0 in checkpoints
    /// written before the field, where it was `seen`.
    #[serde(default)]
    pub processed: usize,
    /// Sum of solver steps.
    pub steps_sum: f64,
    /// Converged samples.
    pub converged: usize,
    /// Seconds of training in this epoch.
    pub seconds: f64,
    /// Samples solved again by the fallback method.
    #[serde(default)]
    pub fallbacks: usize,
    /// Sum of adjoint iterations.
    #[serde(default)]
    pub adjoint_steps_sum: f64,
    /// Samples whose adjoint solve stopped above its tolerance.
    #[serde(default)]
    pub adjoint_unconverged: usize,
    /// Samples that kept the parameterization's weaker certificate.
    #[serde(default)]
    pub weaker_certificates: usize,
    /// The largest proven relative error bound of a certified adjoint (None without one).
    #[serde(default)]
    pub adjoint_max_bound: Option<f64>,
    /// The largest a-priori bound of a Jacobian-free or phantom gradient (None without one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adjoint_max_apriori: Option<f64>,
}

impl PartialEpoch {
    /// Equilibria solved (see the field).
    pub fn solves(&self) -> usize {
        if self.solves == 0 {
            self.seen
        } else {
            self.solves
        }
    }

    /// Items processed (see the field).
    pub fn processed(&self) -> usize {
        if self.processed == 0 {
            self.seen
        } else {
            self.processed
        }
    }
}

/// A model with its variables.
pub struct Loaded {
    /// The variables (weights and batch-norm statistics).
    pub varmap: VarMap,
    /// The model.
    pub model: ImplicitClassifier,
    /// The config it was trained with.
    pub config: TrainConfig,
    /// The run state.
    pub state: RunState,
    /// The optimizer state: empty from [`load`] ([`load_optimizer`] reads it for a resume).
    pub optimizer: HashMap<String, Tensor>,
}

/// Builds the model of `cfg` on `device` (f32).
pub fn build(cfg: &TrainConfig, device: &Device) -> Result<(VarMap, ImplicitClassifier)> {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
    let model = ImplicitClassifier::new(cfg.model.clone(), vb)?;
    Ok((varmap, model))
}

/// The weight average of a run's `last` checkpoint (the `best-ema` folder holds it as its
/// weights instead).
const EMA: &str = "ema.safetensors";
/// The warm starts of a run (`train.warm_start`): the equilibria its next solves start from.
const EQUILIBRIA: &str = "equilibria.safetensors";

/// The marker written last into a new checkpoint folder: without it a `.NAME.tmp` folder is
/// an interrupted write.
const COMPLETE: &str = ".complete";

fn sync_file(path: &Path) -> Result<()> {
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .with_context(|| format!("cannot sync {}", path.display()))
}

/// Syncs a folder's entries (its renames and new files) to disk; a no-op where folders
/// cannot be opened for that.
fn sync_dir(path: &Path) {
    if let Ok(f) = std::fs::File::open(path) {
        let _ = f.sync_all();
    }
}

/// The temporary and the previous copy of checkpoint folder `dir`: `.NAME.tmp`, `.NAME.old`.
fn siblings(dir: &Path) -> (PathBuf, PathBuf) {
    let parent = dir.parent().unwrap_or(Path::new("."));
    let name = dir.file_name().and_then(|n| n.to_str()).unwrap_or("ckpt");
    (
        parent.join(format!(".{name}.tmp")),
        parent.join(format!(".{name}.old")),
    )
}

fn has_files(d: &Path) -> bool {
    ["config.toml", "weights.safetensors", "state.json"]
        .iter()
        .all(|f| d.join(f).is_file())
}

/// Writes a checkpoint folder at `dir` so that a crash at any point (a killed process or a
/// power loss) leaves a complete checkpoint that [`load`] finds: the new one is written and
/// synced in `.NAME.tmp` and marked complete, the current one is renamed to `.NAME.old`,
/// the new one renamed into place (each rename synced in the parent folder), and only then
/// is the old one removed. [`resolve`] takes `dir`, else a complete `.NAME.tmp`, else
/// `.NAME.old`.
pub fn save(
    dir: &Path,
    varmap: &VarMap,
    optimizer: &HashMap<String, Tensor>,
    cfg: &TrainConfig,
    state: &RunState,
    ema: Option<&HashMap<String, Tensor>>,
    equilibria: Option<&HashMap<String, Tensor>>,
) -> Result<()> {
    save_with(
        dir,
        varmap,
        optimizer,
        &cfg.to_toml()?,
        state,
        ema,
        equilibria,
    )
}

/// [`save`] with the config as TOML text (graph runs have their own config type).
pub fn save_with(
    dir: &Path,
    varmap: &VarMap,
    optimizer: &HashMap<String, Tensor>,
    config_toml: &str,
    state: &RunState,
    ema: Option<&HashMap<String, Tensor>>,
    equilibria: Option<&HashMap<String, Tensor>>,
) -> Result<()> {
    let parent = dir.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent)
        .with_context(|| format!("cannot create {}", parent.display()))?;
    let (tmp, old) = siblings(dir);
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp)?;
    varmap
        .save(tmp.join("weights.safetensors"))
        .context("cannot write weights")?;
    candle_core::safetensors::save(optimizer, tmp.join("optimizer.safetensors"))
        .context("cannot write optimizer state")?;
    std::fs::write(tmp.join("config.toml"), config_toml)?;
    // The config the weights were trained with, bound to them: `load` refuses a config.toml
    // edited since (a changed rate keeps every shape and changes every result).
    let mut state_json = serde_json::to_value(state)?;
    if let serde_json::Value::Object(m) = &mut state_json {
        m.insert(TRAINED_CONFIG.into(), config_toml.into());
    }
    std::fs::write(
        tmp.join("state.json"),
        serde_json::to_string_pretty(&state_json)?,
    )?;
    let mut files = vec![
        "weights.safetensors",
        "optimizer.safetensors",
        "config.toml",
        "state.json",
    ];
    if let Some(ema) = ema {
        candle_core::safetensors::save(ema, tmp.join(EMA))
            .context("cannot write the weight average")?;
        files.push(EMA);
    }
    if let Some(eq) = equilibria {
        candle_core::safetensors::save(eq, tmp.join(EQUILIBRIA))
            .context("cannot write the warm starts")?;
        files.push(EQUILIBRIA);
    }
    // One mode for every file: the safetensors writer creates its files 0600, the others
    // get the usual 0666 less the umask; config.toml's is the one a user expects.
    let mode = std::fs::metadata(tmp.join("config.toml"))?.permissions();
    for f in files {
        std::fs::set_permissions(tmp.join(f), mode.clone())?;
        sync_file(&tmp.join(f))?;
    }
    std::fs::write(tmp.join(COMPLETE), b"")?;
    sync_file(&tmp.join(COMPLETE))?;
    sync_dir(&tmp);
    sync_dir(parent);
    if has_files(dir) {
        // The current checkpoint becomes the previous one (an older .old goes first).
        let _ = std::fs::remove_dir_all(&old);
        std::fs::rename(dir, &old)?;
        sync_dir(parent);
    } else if dir.exists() {
        // An incomplete folder under the final name (never left by this function).
        let _ = std::fs::remove_dir_all(dir);
    }
    std::fs::rename(&tmp, dir)
        .with_context(|| format!("cannot move the checkpoint into {}", dir.display()))?;
    sync_dir(parent);
    let _ = std::fs::remove_dir_all(&old);
    sync_dir(parent);
    Ok(())
}

/// The checkpoint folder for `path`: the folder itself, or a run folder's `best`; when a
/// crash interrupted [`save`], the complete new copy (`.NAME.tmp` with its marker) or else
/// the previous one (`.NAME.old`).
pub fn resolve(path: &Path) -> PathBuf {
    let best = path.join("best");
    let (bt, bo) = siblings(&best);
    let dir = if !path.join("weights.safetensors").exists()
        && (best.join("weights.safetensors").exists() || bt.is_dir() || bo.is_dir())
    {
        best
    } else {
        path.to_path_buf()
    };
    if has_files(&dir) {
        return dir;
    }
    let (tmp, old) = siblings(&dir);
    if has_files(&tmp) && tmp.join(COMPLETE).is_file() {
        return tmp;
    }
    if has_files(&old) {
        return old;
    }
    dir
}

/// The resolved folder of the checkpoint at `path` ([`resolve`]), with its config, weights
/// and state present; an error names what is missing.
pub fn complete_folder(path: &Path) -> Result<PathBuf> {
    let dir = resolve(path);
    if !dir.is_dir() {
        bail!("checkpoint {} does not exist", dir.display());
    }
    for f in ["config.toml", "weights.safetensors", "state.json"] {
        if !dir.join(f).is_file() {
            bail!("checkpoint {} is incomplete: {f} is missing", dir.display());
        }
    }
    Ok(dir)
}

/// The files a reader needs of one checkpoint, read into memory as one consistent copy.
#[derive(Debug)]
pub struct Snapshot {
    /// The folder they were read from.
    pub dir: PathBuf,
    /// config.toml.
    pub config: String,
    /// state.json.
    pub state: String,
    /// weights.safetensors.
    pub weights: Vec<u8>,
}

/// How often [`snapshot`] reads again when a writer replaced the folder meanwhile.
const SNAPSHOT_TRIES: u32 = 50;

/// Reads the checkpoint at `path` ([`complete_folder`]) whole, beside a training run that
/// may be replacing it ([`save`] renames the folder away and a new one into place): the
/// folder's identity (device, inode and change time) is taken before and after the reads,
/// and a copy whose folder changed or vanished meanwhile is read again, so that a reader
/// sees the old checkpoint or the new one, never a mix or the swap. An error in a folder
/// that did not change is returned at once.
pub fn snapshot(path: &Path) -> Result<Snapshot> {
    for attempt in 1..=SNAPSHOT_TRIES {
        let dir = complete_folder(path);
        let read_from = dir.as_ref().ok().cloned();
        let id = read_from.as_deref().and_then(folder_id);
        let read = dir.and_then(|dir| {
            let text = |f: &str| {
                std::fs::read_to_string(dir.join(f))
                    .with_context(|| format!("checkpoint {}: cannot read {f}", dir.display()))
            };
            Ok(Snapshot {
                config: text("config.toml")?,
                state: text("state.json")?,
                weights: std::fs::read(dir.join("weights.safetensors")).with_context(|| {
                    format!(
                        "checkpoint {}: cannot read weights.safetensors",
                        dir.display()
                    )
                })?,
                dir,
            })
        });
        let unchanged = |d: &Path| id.is_some() && folder_id(d) == id;
        match read {
            Ok(snap) if unchanged(&snap.dir) => return Ok(snap),
            Err(e) if attempt == SNAPSHOT_TRIES || !replaced(path, read_from.as_deref(), id) => {
                return Err(e)
            }
            _ => std::thread::sleep(std::time::Duration::from_millis(10 * attempt as u64)),
        }
    }
    bail!(
        "checkpoint {}: replaced {SNAPSHOT_TRIES} times while being read",
        path.display()
    )
}

/// Whether the checkpoint at `path` is no longer folder `read_from` with identity `id` (a
/// missing folder counts as replaced: a writer is between its renames). The path counts as
/// well as the identity: a complete `.NAME.tmp` read during the swap keeps its inode (and,
/// on some file systems, its change time) when it is renamed into place, so that the
/// checkpoint is the same folder under another name and the read from the old name failed.
fn replaced(path: &Path, read_from: Option<&Path>, id: Option<FolderId>) -> bool {
    let dir = resolve(path);
    id.is_none() || read_from != Some(dir.as_path()) || !dir.is_dir() || folder_id(&dir) != id
}

#[cfg(unix)]
type FolderId = (u64, u64, i64, i64);
#[cfg(not(unix))]
type FolderId = std::time::SystemTime;

/// A folder's identity: a renamed-in replacement has another inode (and change time).
#[cfg(unix)]
fn folder_id(dir: &Path) -> Option<FolderId> {
    use std::os::unix::fs::MetadataExt;
    let m = std::fs::metadata(dir).ok()?;
    Some((m.dev(), m.ino(), m.ctime(), m.ctime_nsec()))
}

#[cfg(not(unix))]
fn folder_id(dir: &Path) -> Option<FolderId> {
    std::fs::metadata(dir).ok()?.modified().ok()
}

/// Loads the weights of checkpoint folder `dir` into the variables of `varmap`.
pub fn load_weights(varmap: &mut VarMap, dir: &Path) -> Result<()> {
    let bytes = std::fs::read(dir.join("weights.safetensors")).with_context(|| {
        format!(
            "checkpoint {}: cannot read weights.safetensors",
            dir.display()
        )
    })?;
    load_weights_from(varmap, &bytes, dir)
}

/// Sets the variables of `varmap` from the bytes of a weights.safetensors of checkpoint
/// folder `dir` (named in errors), then checks them ([`check_weights`]).
pub fn load_weights_from(varmap: &mut VarMap, bytes: &[u8], dir: &Path) -> Result<()> {
    let misfit = || {
        format!(
            "checkpoint {}: weights do not fit the model of its config",
            dir.display()
        )
    };
    {
        let data = varmap
            .data()
            .lock()
            .map_err(|_| anyhow::anyhow!("poisoned VarMap lock"))?;
        let device = data
            .values()
            .next()
            .map(|v| v.device().clone())
            .unwrap_or(Device::Cpu);
        let saved = candle_core::safetensors::load_buffer(bytes, &device).with_context(misfit)?;
        for (name, var) in data.iter() {
            let t = saved
                .get(name)
                .with_context(|| format!("{}: variable {name} is missing", misfit()))?;
            var.set(&t.to_dtype(var.dtype())?).with_context(misfit)?;
        }
    }
    check_weights(varmap).with_context(|| format!("checkpoint {}", dir.display()))
}

/// Refuses weights no trained model holds: a NaN or infinite value in any variable, a
/// batch-norm running variance below 0. Every variable, in name order (the first named).
pub fn check_weights(varmap: &VarMap) -> Result<()> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("poisoned VarMap lock"))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let v: Vec<f64> = data[name]
            .as_tensor()
            .flatten_all()?
            .to_dtype(DType::F64)?
            .to_vec1()?;
        if let Some(bad) = v.iter().find(|x| !x.is_finite()) {
            bail!("variable {name} holds {bad} (a corrupt or diverged checkpoint): refused");
        }
        if name.ends_with("running_var") {
            if let Some(neg) = v.iter().find(|x| **x < 0.0) {
                bail!("variable {name}: a batch-norm running variance of {neg}, below 0: refused");
            }
        }
    }
    Ok(())
}

/// The key of state.json that holds the config the weights were trained with.
const TRAINED_CONFIG: &str = "trained_config";

/// The run state of checkpoint folder `dir`, after checking that its config.toml is the one
/// its weights were trained with (checkpoints written before that record pass unchecked).
pub fn load_state(dir: &Path) -> Result<RunState> {
    let text = std::fs::read_to_string(dir.join("state.json"))?;
    let now = std::fs::read_to_string(dir.join("config.toml"))?;
    parse_state(&text, &now, dir)
}

/// [`load_state`] of the texts of state.json and config.toml of checkpoint folder `dir`.
pub fn parse_state(text: &str, now: &str, dir: &Path) -> Result<RunState> {
    let value: serde_json::Value = serde_json::from_str(text)
        .with_context(|| format!("checkpoint {}: corrupt state.json", dir.display()))?;
    if let Some(trained) = value.get(TRAINED_CONFIG).and_then(|v| v.as_str()) {
        let keys = differing_keys(trained, now)
            .with_context(|| format!("checkpoint {}: config.toml", dir.display()))?;
        if !keys.is_empty() {
            bail!(
                "checkpoint {}: config.toml differs from the config its weights were trained with ({}); restore it (state.json's `{TRAINED_CONFIG}` holds the original)",
                dir.display(),
                keys.join(", ")
            );
        }
    }
    serde_json::from_value(value)
        .with_context(|| format!("checkpoint {}: corrupt state.json", dir.display()))
}

/// The dotted keys whose values differ between two TOML texts (added or removed included).
fn differing_keys(a: &str, b: &str) -> Result<Vec<String>> {
    fn flatten(
        prefix: &str,
        v: &toml::Value,
        out: &mut std::collections::BTreeMap<String, String>,
    ) {
        match v {
            toml::Value::Table(t) => {
                for (k, v) in t {
                    let key = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    flatten(&key, v, out);
                }
            }
            other => {
                out.insert(prefix.to_string(), other.to_string());
            }
        }
    }
    let parse = |t: &str| -> Result<std::collections::BTreeMap<String, String>> {
        let v: toml::Value = toml::from_str(t)?;
        let mut out = Default::default();
        flatten("", &v, &mut out);
        Ok(out)
    };
    let (a, b) = (parse(a)?, parse(b)?);
    let mut keys: Vec<String> = a
        .iter()
        .filter(|(k, v)| b.get(*k) != Some(v))
        .map(|(k, _)| k.clone())
        .chain(b.keys().filter(|k| !a.contains_key(*k)).cloned())
        .collect();
    keys.sort();
    keys.dedup();
    Ok(keys)
}

/// Sets every variable of `to` from the one of the same name in `from`, converted to its
/// dtype; a variable `from` lacks is an error.
pub fn copy_vars(from: &VarMap, to: &VarMap) -> Result<()> {
    let src = from
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("poisoned VarMap lock"))?;
    let dst = to
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("poisoned VarMap lock"))?;
    for (name, var) in dst.iter() {
        let v = src
            .get(name)
            .ok_or_else(|| anyhow::anyhow!("variable {name} is missing from the checkpoint"))?;
        var.set(&v.as_tensor().to_dtype(var.dtype())?)?;
    }
    Ok(())
}

/// Loads a checkpoint folder: config, weights, optimizer and run state.
pub fn load(path: &Path, device: &Device) -> Result<Loaded> {
    let snap = snapshot(path)?;
    let dir = &snap.dir;
    let config =
        TrainConfig::from_toml(&snap.config, &dir.join("config.toml").display().to_string())?;
    let (mut varmap, model) = build(&config, device)?;
    load_weights_from(&mut varmap, &snap.weights, dir)?;
    let state = parse_state(&snap.state, &snap.config, dir)?;
    Ok(Loaded {
        varmap,
        model,
        config,
        state,
        optimizer: HashMap::new(),
    })
}

/// The optimizer state of a checkpoint folder, which only a resume needs (`eval`, `predict`
/// and `certify` do not read it): a missing or corrupt file is an error.
pub fn load_optimizer(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    let opt_path = resolve(path).join("optimizer.safetensors");
    if !opt_path.is_file() {
        bail!(
            "checkpoint {}: optimizer.safetensors is missing (an exact resume needs it)",
            path.display()
        );
    }
    candle_core::safetensors::load(&opt_path, device)
        .with_context(|| format!("checkpoint {}: corrupt optimizer state", path.display()))
}

/// The warm starts saved in a checkpoint folder by a run with `train.warm_start`, which an
/// exact resume needs: a missing or corrupt file is an error.
pub fn load_equilibria(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    let p = resolve(path).join(EQUILIBRIA);
    if !p.is_file() {
        bail!(
            "checkpoint {}: {EQUILIBRIA} is missing (the run starts its solves from its last equilibria, train.warm_start)",
            path.display()
        );
    }
    candle_core::safetensors::load(&p, device)
        .with_context(|| format!("checkpoint {}: corrupt warm starts", path.display()))
}

/// The weight average saved in a checkpoint folder by a run with `train.ema` (a resume needs
/// it): a missing or corrupt file is an error.
pub fn load_ema(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    let p = resolve(path).join(EMA);
    if !p.is_file() {
        bail!(
            "checkpoint {}: {EMA} is missing (the run keeps a weight average, train.ema)",
            path.display()
        );
    }
    candle_core::safetensors::load(&p, device)
        .with_context(|| format!("checkpoint {}: corrupt weight average", path.display()))
}

/// The same model in f64 (its weights converted): what `cdeq certify` checks, so that the
/// f32 rounding of W(u) does not show up as a violated certificate on its boundary.
pub fn to_f64(l: &Loaded, device: &Device) -> Result<(VarMap, ImplicitClassifier)> {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F64, device);
    let model = ImplicitClassifier::new(l.config.model.clone(), vb)?;
    copy_vars(&l.varmap, &varmap)?;
    Ok((varmap, model))
}

/// The trainable variables (batch-norm running statistics excluded), by name.
pub fn trainable(varmap: &VarMap) -> Vec<(String, candle_core::Var)> {
    let data = varmap.data().lock().expect("VarMap lock");
    let mut v: Vec<(String, candle_core::Var)> = data
        .iter()
        .filter(|(n, _)| !n.contains("running_"))
        .map(|(n, v)| (n.clone(), v.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// The checkpoint fuzz target's entry point (`fuzz/fuzz_targets/checkpoint.rs`), also run by
/// the test suite: `data` split in three at its first two 0xff bytes becomes config.toml,
/// state.json and weights.safetensors of a checkpoint folder; [`load`] must load it or
/// refuse it with an error, never panic.
#[doc(hidden)]
pub fn fuzz_load(data: &[u8]) {
    let mut parts = data.splitn(3, |&b| b == 0xff);
    let (cfg, state, weights) = (
        parts.next().unwrap_or(&[]),
        parts.next().unwrap_or(&[]),
        parts.next().unwrap_or(&[]),
    );
    let Ok(dir) = tempfile::tempdir() else { return };
    let ck = dir.path().join("ck");
    if std::fs::create_dir_all(&ck).is_err() {
        return;
    }
    let _ = std::fs::write(ck.join("config.toml"), cfg);
    let _ = std::fs::write(ck.join("state.json"), state);
    let _ = std::fs::write(ck.join("weights.safetensors"), weights);
    let _ = load(&ck, &Device::Cpu);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A complete `.NAME.tmp` read during a save and then renamed into place is the same
    /// folder under another name: its identity may not change (the change time is coarse),
    /// so the move itself must count as a replacement, or the failed read from the old
    /// name is returned as the checkpoint's error.
    #[test]
    fn a_temporary_copy_renamed_into_place_counts_as_replaced() {
        let parent = tempfile::tempdir().unwrap();
        let dir = parent.path().join("last");
        let (tmp, _) = siblings(&dir);
        std::fs::create_dir_all(&tmp).unwrap();
        for f in ["config.toml", "weights.safetensors", "state.json", COMPLETE] {
            std::fs::write(tmp.join(f), b"x").unwrap();
        }
        assert_eq!(resolve(&dir), tmp);
        let id_before = folder_id(&tmp);
        assert!(!replaced(&dir, Some(&tmp), id_before));
        std::fs::rename(&tmp, &dir).unwrap();
        // The identity the renamed folder has now, as when the rename kept the change time.
        let id_after = folder_id(&dir);
        assert!(replaced(&dir, Some(&tmp), id_after));
        assert!(!replaced(&dir, Some(&dir), id_after));
    }
}
