//! `cdeq certify --search` and `--matrix`: the sharpest certified rate of each condition of
//! Table I for each sample's W(u) of a checkpoint, or for matrices from a file
//! ([`contractive_deq::search`]), with one JSON line per sample and condition and a summary
//! per condition.

use std::io::Write;
use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use contractive_deq::model::{ImplicitClassifier, Mode};
use contractive_deq::search::{search_conditions, Condition, SearchConfig, SearchStatus};
use contractive_deq_datasets::Batcher;
use faer::MatRef;
use rayon::prelude::*;
use serde::Serialize;

use crate::certify::{summary, Summary};

/// One sample under one condition (a line of `--output`).
#[derive(Debug, Clone, Serialize)]
pub struct SearchLine {
    /// Index of the sample (test-set order, or the matrix's index in the file).
    pub sample: usize,
    /// The condition's label (fr_cts_mone, ...).
    pub condition: &'static str,
    /// Whether a certificate was found and passed the exact check.
    pub certified: bool,
    /// The certified rate c (continuous) or factor rho (discrete), if certified.
    pub rate: Option<f64>,
    /// The sharpest rate the search reached (contracting or not).
    pub best_rate: f64,
    /// The spectral bound no certificate of the condition can beat.
    pub rate_bound: f64,
    /// Whether the method of centers converged, or the bound ruled contraction out.
    pub status: SearchStatus,
    /// Newton steps.
    pub newton_steps: usize,
    /// Seconds.
    pub seconds: f64,
}

/// One condition over all samples.
#[derive(Debug, Clone, Serialize)]
pub struct ConditionSummary {
    /// The condition's label.
    pub condition: &'static str,
    /// "c" (continuous time) or "rho" (discrete time).
    pub rate_kind: &'static str,
    /// Samples with a certificate.
    pub certified: usize,
    /// certified / samples.
    pub certified_fraction: f64,
    /// Certified rates, over the certified samples.
    pub rate: Summary,
    /// Sharpest rate reached, over all samples.
    pub best_rate: Summary,
    /// Samples whose search ran out of Newton steps.
    pub not_converged: usize,
    /// Samples the spectral bound ruled out without a search.
    pub ruled_out: usize,
    /// Mean seconds per sample.
    pub seconds_per_sample: f64,
}

/// What `--search` reports.
#[derive(Debug, Clone, Serialize)]
pub struct SearchReport {
    /// Samples searched.
    pub samples: usize,
    /// Size of W.
    pub n: usize,
    /// One entry per condition, in the order asked.
    pub conditions: Vec<ConditionSummary>,
    /// Samples certified under none of the conditions asked (`cdeq certify` then exits 1).
    pub uncertified: usize,
    /// Wall-clock seconds in all (samples in parallel).
    pub seconds: f64,
}

/// The conditions named (all eight when empty).
pub fn conditions(names: &[String]) -> Result<Vec<Condition>> {
    if names.is_empty() {
        return Ok(Condition::all());
    }
    names
        .iter()
        .map(|s| Condition::parse(s.trim()).map_err(|e| anyhow::anyhow!("--conditions: {e}")))
        .collect()
}

/// Collects the lines of many samples into the report.
struct Collector<'a> {
    conditions: Vec<Condition>,
    lines: Vec<SearchLine>,
    output: Option<&'a mut dyn Write>,
    start: Instant,
    n: usize,
    samples: usize,
}

impl<'a> Collector<'a> {
    fn new(conditions: Vec<Condition>, output: Option<&'a mut dyn Write>) -> Self {
        Collector {
            conditions,
            lines: Vec::new(),
            output,
            start: Instant::now(),
            n: 0,
            samples: 0,
        }
    }

    /// Searches the row-major n x n matrices `ws` (samples `first..`) in parallel; writes
    /// their lines at once, so a crash loses nothing already searched.
    fn add(&mut self, ws: &[Vec<f64>], n: usize, first: usize, cfg: &SearchConfig) -> Result<()> {
        self.n = n;
        let conds = &self.conditions;
        let results: Vec<_> = ws
            .par_iter()
            .map(|w| search_conditions(MatRef::from_row_major_slice(w, n, n), conds, cfg))
            .collect::<std::result::Result<_, _>>()?;
        for (i, rs) in results.into_iter().enumerate() {
            for r in rs {
                let line = SearchLine {
                    sample: first + i,
                    condition: r.condition.name(),
                    certified: r.certified.is_some(),
                    rate: r.certified_rate(),
                    best_rate: r.best_rate,
                    rate_bound: r.rate_bound,
                    status: r.status,
                    newton_steps: r.newton_steps,
                    seconds: r.seconds,
                };
                if let Some(out) = self.output.as_deref_mut() {
                    serde_json::to_writer(&mut *out, &line)?;
                    writeln!(out)?;
                }
                self.lines.push(line);
            }
        }
        if let Some(out) = self.output.as_deref_mut() {
            out.flush()?;
        }
        self.samples += ws.len();
        Ok(())
    }

    fn finish(self) -> Result<SearchReport> {
        if self.samples == 0 {
            bail!("no matrix was searched: searching nothing is not a result");
        }
        let conditions = self
            .conditions
            .iter()
            .map(|c| {
                let of: Vec<&SearchLine> = self
                    .lines
                    .iter()
                    .filter(|l| l.condition == c.name())
                    .collect();
                let certified: Vec<f64> = of.iter().filter_map(|l| l.rate).collect();
                ConditionSummary {
                    condition: c.name(),
                    rate_kind: match c.time {
                        contractive_deq::search::Domain::Continuous => "c",
                        contractive_deq::search::Domain::Discrete => "rho",
                    },
                    certified: certified.len(),
                    certified_fraction: certified.len() as f64 / of.len() as f64,
                    rate: summary(certified),
                    best_rate: summary(of.iter().map(|l| l.best_rate).collect()),
                    not_converged: of
                        .iter()
                        .filter(|l| l.status == SearchStatus::MaxIter)
                        .count(),
                    ruled_out: of
                        .iter()
                        .filter(|l| l.status == SearchStatus::RuledOut)
                        .count(),
                    seconds_per_sample: of.iter().map(|l| l.seconds).sum::<f64>() / of.len() as f64,
                }
            })
            .collect();
        let mut certified_samples: Vec<usize> = self
            .lines
            .iter()
            .filter(|l| l.certified)
            .map(|l| l.sample)
            .collect();
        certified_samples.sort_unstable();
        certified_samples.dedup();
        Ok(SearchReport {
            samples: self.samples,
            n: self.n,
            conditions,
            uncertified: self.samples - certified_samples.len(),
            seconds: self.start.elapsed().as_secs_f64(),
        })
    }
}

/// Searches up to `limit` test samples' W(u) of a model (its f64 copy); with `save`, also
/// writes those matrices to a `.npy` file (b x n x n, f64, test-set order) that
/// [`search_file`] reads back.
#[allow(clippy::too_many_arguments)]
pub fn search_checkpoint(
    model: &ImplicitClassifier,
    batcher: &Batcher,
    device: &Device,
    limit: usize,
    conditions: Vec<Condition>,
    cfg: &SearchConfig,
    output: Option<&mut dyn Write>,
    save: Option<&Path>,
) -> Result<SearchReport> {
    if let Some(path) = save {
        if path.extension().and_then(|e| e.to_str()) != Some("npy") {
            bail!("--save-matrices {}: expected a .npy file", path.display());
        }
    }
    if crate::dist::size() > 1 {
        if save.is_some() {
            bail!("--save-matrices over several MPI ranks: each rank holds only its share of the matrices; save them from one process");
        }
        return search_sharded(model, batcher, device, limit, conditions, cfg, output);
    }
    let mut saved: Vec<f64> = Vec::new();
    let mut col = Collector::new(conditions, output);
    for batch in batcher.epoch(0, 0, device) {
        if col.samples >= limit {
            break;
        }
        let batch = batch?;
        let images = batch.images.to_dtype(DType::F64)?;
        let out = model.forward_mode(&images, Mode::Eval)?;
        let (syn, _) = model.deq().synaptic(&out.features)?;
        let take = batch.indices.len().min(limit - col.samples);
        let mut ws = Vec::with_capacity(take);
        let mut n = 0;
        for i in 0..take {
            let (w, _, q) = contractive_deq::parameterization::certificate_matrices(&syn, i)?;
            n = q.len();
            ws.push(w);
        }
        let first = col.samples;
        col.add(&ws, n, first, cfg)?;
        if save.is_some() {
            saved.extend(ws.iter().flatten());
        }
        eprintln!(
            "searched {} samples ({:.1} s)",
            col.samples,
            col.start.elapsed().as_secs_f64()
        );
    }
    if let (Some(path), n) = (save, col.n) {
        if n > 0 {
            let b = saved.len() / (n * n);
            Tensor::from_vec(saved, (b, n, n), &Device::Cpu)?
                .write_npy(path)
                .with_context(|| format!("--save-matrices {}", path.display()))?;
        }
    }
    col.finish()
}

/// One search line as ranks exchange it (the condition by its index in the list asked).
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
struct WireLine {
    sample: usize,
    condition: usize,
    certified: bool,
    rate: Option<f64>,
    best_rate: f64,
    rate_bound: f64,
    status: SearchStatus,
    newton_steps: usize,
    seconds: f64,
}

/// [`search_checkpoint`] over several MPI ranks: each searches every N-th batch, and every
/// rank gathers all lines; they are written and summarized in sample order, as one process
/// writes them (rank 0 writes the output, at the end rather than batch by batch).
fn search_sharded(
    model: &ImplicitClassifier,
    batcher: &Batcher,
    device: &Device,
    limit: usize,
    conditions: Vec<Condition>,
    cfg: &SearchConfig,
    output: Option<&mut dyn Write>,
) -> Result<SearchReport> {
    let bs = batcher.batch_size();
    let mut local = Collector::new(conditions.clone(), None);
    for (index, batch) in crate::dist::my_batches(batcher, device) {
        let before = index * bs;
        if before >= limit {
            break;
        }
        let batch = batch?;
        let images = batch.images.to_dtype(DType::F64)?;
        let out = model.forward_mode(&images, Mode::Eval)?;
        let (syn, _) = model.deq().synaptic(&out.features)?;
        let take = batch.indices.len().min(limit - before);
        let mut ws = Vec::with_capacity(take);
        let mut n = 0;
        for i in 0..take {
            let (w, _, q) = contractive_deq::parameterization::certificate_matrices(&syn, i)?;
            n = q.len();
            ws.push(w);
        }
        local.add(&ws, n, before, cfg)?;
        if crate::dist::is_root() {
            eprintln!(
                "rank 0 of {}: searched {} samples ({:.1} s)",
                crate::dist::size(),
                local.samples,
                local.start.elapsed().as_secs_f64()
            );
        }
    }
    let index_of = |name: &str| conditions.iter().position(|c| c.name() == name);
    let wire: Vec<WireLine> = local
        .lines
        .iter()
        .map(|l| WireLine {
            sample: l.sample,
            condition: index_of(l.condition).expect("a condition asked"),
            certified: l.certified,
            rate: l.rate,
            best_rate: l.best_rate,
            rate_bound: l.rate_bound,
            status: l.status,
            newton_steps: l.newton_steps,
            seconds: l.seconds,
        })
        .collect();
    let parts = crate::dist::all_gather(vec![(local.n, local.samples, wire)])?;
    let mut col = Collector::new(conditions, output);
    col.start = local.start;
    let mut lines = Vec::new();
    for (n, samples, wire) in parts {
        col.n = col.n.max(n);
        col.samples += samples;
        lines.extend(wire);
    }
    lines.sort_by_key(|l| (l.sample, l.condition));
    for l in lines {
        let line = SearchLine {
            sample: l.sample,
            condition: col.conditions[l.condition].name(),
            certified: l.certified,
            rate: l.rate,
            best_rate: l.best_rate,
            rate_bound: l.rate_bound,
            status: l.status,
            newton_steps: l.newton_steps,
            seconds: l.seconds,
        };
        if let Some(out) = col.output.as_deref_mut() {
            serde_json::to_writer(&mut *out, &line)?;
            writeln!(out)?;
        }
        col.lines.push(line);
    }
    if let Some(out) = col.output.as_deref_mut() {
        out.flush()?;
    }
    col.finish()
}

/// The largest n the semidefinite search takes from a file.
pub const MAX_SEARCH_N: usize = 256;

/// The matrices of a `.npy` or safetensors file: one n x n tensor or a batch b x n x n
/// (`tensor` names it in a safetensors file with several).
pub fn load_matrices(path: &Path, tensor: Option<&str>) -> Result<(Vec<Vec<f64>>, usize)> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    let t: Tensor = match ext {
        "npy" => {
            check_npy(path)?;
            Tensor::read_npy(path).with_context(|| format!("{}", path.display()))?
        }
        "safetensors" => {
            let all = candle_core::safetensors::load(path, &Device::Cpu)
                .with_context(|| format!("{}", path.display()))?;
            match tensor {
                Some(name) => all.get(name).cloned().with_context(|| {
                    let mut names: Vec<&String> = all.keys().collect();
                    names.sort();
                    format!("{}: no tensor `{name}` (it has {names:?})", path.display())
                })?,
                None if all.len() == 1 => all.into_values().next().expect("one tensor"),
                None => {
                    let mut names: Vec<&String> = all.keys().collect();
                    names.sort();
                    bail!(
                        "{}: {} tensors ({names:?}); name one with --tensor",
                        path.display(),
                        names.len()
                    )
                }
            }
        }
        _ => bail!("{}: expected a .npy or .safetensors file", path.display()),
    };
    let t = t.to_dtype(DType::F64)?;
    let dims = t.dims().to_vec();
    let (b, n) = match dims[..] {
        [r, c] if r == c && r > 0 => (1, r),
        [b, r, c] if r == c && r > 0 && b > 0 => (b, r),
        _ => bail!(
            "{}: W must be n x n or a batch b x n x n, got shape {dims:?}",
            path.display()
        ),
    };
    if n > MAX_SEARCH_N {
        bail!(
            "{}: n = {n} is beyond the search's limit of {MAX_SEARCH_N} (its time grows about as n^3: measured on 2 cores, 0.8 s per matrix and condition at n = 64, so about a minute at 256 and days at 5,000)",
            path.display()
        );
    }
    if b.checked_mul(n * n) != Some(t.elem_count()) {
        bail!(
            "{}: the header's shape {dims:?} does not match its {} values",
            path.display(),
            t.elem_count()
        );
    }
    let flat: Vec<f64> = t.flatten_all()?.to_vec1()?;
    if let Some(i) = flat.iter().position(|v| !v.is_finite()) {
        bail!("{}: entry {i} is not finite ({})", path.display(), flat[i]);
    }
    Ok((flat.chunks(n * n).take(b).map(<[f64]>::to_vec).collect(), n))
}

/// Checks a `.npy` file's header against the file before any reader allocates what it
/// declares: the magic, a version 1 to 3 header, a `descr` of a numeric dtype, a `shape`
/// whose element count times the dtype's size is exactly the bytes after the header.
fn check_npy(path: &Path) -> Result<()> {
    use std::io::Read;
    let cannot = || format!("cannot read {}", path.display());
    let mut file = std::fs::File::open(path).with_context(cannot)?;
    let file_len = file.metadata().with_context(cannot)?.len() as usize;
    // The header alone (its length field says how much): the data are read once, by the
    // reader that follows.
    let mut bytes = vec![0u8; 12.min(file_len)];
    file.read_exact(&mut bytes).with_context(cannot)?;
    let bad = |why: String| anyhow::anyhow!("{}: not a valid .npy file: {why}", path.display());
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(bad("no .npy magic".into()));
    }
    let (len, start): (usize, usize) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => return Err(bad(format!("format version {v}"))),
    };
    let end = start
        .checked_add(len)
        .filter(|&e| e <= file_len)
        .ok_or_else(|| bad(format!("a {len}-byte header in a {file_len}-byte file")))?;
    bytes.resize(end, 0);
    if end > 12 {
        file.read_exact(&mut bytes[12..]).with_context(cannot)?;
    }
    let header = std::str::from_utf8(&bytes[start..end])
        .map_err(|_| bad("a header that is not text".into()))?;
    let field = |key: &str| -> Option<&str> {
        let at = header.find(&format!("'{key}'"))? + key.len() + 2;
        Some(header[at..].trim_start().strip_prefix(':')?.trim_start())
    };
    let descr = field("descr")
        .and_then(|d| d.strip_prefix('\''))
        .and_then(|d| d.split('\'').next())
        .ok_or_else(|| bad("no 'descr'".into()))?;
    let size: usize = match descr.trim_start_matches(['<', '>', '|', '=']) {
        "f8" | "i8" | "u8" => 8,
        "f4" | "i4" | "u4" => 4,
        "f2" | "i2" | "u2" => 2,
        "i1" | "u1" | "b1" => 1,
        other => return Err(bad(format!("dtype {other:?} (numeric dtypes only)"))),
    };
    let shape = field("shape")
        .and_then(|s| s.strip_prefix('('))
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| bad("no 'shape'".into()))?;
    let mut count: Option<usize> = Some(1);
    for d in shape.split(',').map(str::trim).filter(|d| !d.is_empty()) {
        let d: usize = d
            .trim_end_matches('L')
            .parse()
            .map_err(|_| bad(format!("a shape entry {d:?}")))?;
        count = count.and_then(|c| c.checked_mul(d));
    }
    let want = count.and_then(|c| c.checked_mul(size));
    if want != Some(file_len - end) {
        return Err(bad(format!(
            "its header's shape ({shape}) of {descr} declares {} bytes of data, the file holds {}",
            want.map_or("more than 2^64".to_string(), |w| w.to_string()),
            file_len - end
        )));
    }
    Ok(())
}

/// The `.npy` fuzz target's work: `data` written as a `.npy` file and read by
/// [`load_matrices`], which must refuse it with an error or read it, never panic.
#[doc(hidden)]
pub fn fuzz_matrices(data: &[u8]) {
    let Ok(dir) = tempfile::tempdir() else { return };
    let p = dir.path().join("fuzz.npy");
    if std::fs::write(&p, data).is_ok() {
        let _ = load_matrices(&p, None);
    }
}

/// Searches the matrices of a file.
pub fn search_file(
    path: &Path,
    tensor: Option<&str>,
    limit: usize,
    conditions: Vec<Condition>,
    cfg: &SearchConfig,
    output: Option<&mut dyn Write>,
) -> Result<SearchReport> {
    let (ws, n) = load_matrices(path, tensor)?;
    let mut col = Collector::new(conditions, output);
    let take = ws.len().min(limit);
    for (k, chunk) in ws[..take].chunks(64).enumerate() {
        col.add(chunk, n, k * 64, cfg)?;
    }
    col.finish()
}
