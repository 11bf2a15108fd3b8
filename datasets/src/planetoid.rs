//! The Planetoid citation graphs (Cora, CiteSeer, PubMed) in their raw release format, the
//! files `ind.NAME.{x,y,tx,ty,allx,ally,graph,test.index}` that PyG's and DGL's loaders read,
//! with the standard public split.
//!
//! The reading is the usual one (Kipf & Welling's): features and labels are `allx` / `tx` and
//! `ally` / `ty` stacked, the test rows put at the nodes `test.index` names; training nodes
//! are the first `len(y)`, validation the next 500 (never into the test block), test the nodes
//! of `test.index`; features may be any float (PubMed's are TF-IDF weights). Edges come
//! from the adjacency dict, both directions, without self loops or duplicates, sorted.
//! Where `test.index` has gaps (CiteSeer: 15 isolated nodes have no row in `tx` / `ty`),
//! those nodes get zero features and class 0 and are in no split, as the standard readers
//! do; a node listed twice is an error.

use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};
use crate::pickle::{self, Obj, Value};

pub use crate::graph::Graph;

/// A dense numpy array read from a pickle.
struct Array {
    shape: Vec<usize>,
    values: Vec<f64>,
}

fn bad(path: &Path, what: impl Into<String>) -> DataError {
    DataError::format(path, what)
}

fn tuple(o: &Obj) -> Option<Vec<Obj>> {
    match &*o.borrow() {
        Value::Tuple(t) => Some(t.clone()),
        _ => None,
    }
}

fn int(o: &Obj) -> Option<i64> {
    match &*o.borrow() {
        Value::Int(i) => Some(*i),
        _ => None,
    }
}

fn bytes(o: &Obj) -> Option<Vec<u8>> {
    match &*o.borrow() {
        Value::Bytes(b) => Some(b.clone()),
        _ => None,
    }
}

/// A numpy array: `_reconstruct(ndarray, ...)` built with (version, shape, dtype, fortran,
/// raw bytes); dtypes i1/i2/i4/i8, u1..u8, f4/f8, b1, little- or big-endian.
fn array(o: &Obj, path: &Path) -> Result<Array> {
    let err = |w: &str| bad(path, format!("not a numpy array: {w}"));
    let v = o.borrow();
    let Value::Object {
        class,
        state: Some(state),
        ..
    } = &*v
    else {
        return Err(err("no state"));
    };
    if class.borrow().class_name().as_deref() != Some("numpy.core.multiarray._reconstruct") {
        return Err(err("another class"));
    }
    let st = tuple(state).ok_or_else(|| err("state"))?;
    let [_, shape, dtype, fortran, raw] = st.as_slice() else {
        return Err(err("state of another length"));
    };
    let shape: Vec<usize> = tuple(shape)
        .ok_or_else(|| err("shape"))?
        .iter()
        .map(|d| int(d).and_then(|d| usize::try_from(d).ok()))
        .collect::<Option<_>>()
        .ok_or_else(|| err("shape"))?;
    if matches!(&*fortran.borrow(), Value::Bool(true)) && shape.len() > 1 {
        return Err(err("Fortran order"));
    }
    let dt = dtype.borrow();
    let Value::Object {
        args,
        state: dstate,
        ..
    } = &*dt
    else {
        return Err(err("dtype"));
    };
    let descr = tuple(args)
        .and_then(|a| a.first().and_then(bytes))
        .ok_or_else(|| err("dtype"))?;
    let big = dstate
        .as_ref()
        .and_then(tuple)
        .and_then(|s| s.get(1).and_then(bytes))
        .is_some_and(|e| e == b">");
    let descr = String::from_utf8_lossy(&descr).to_string();
    // Only the dtypes these files hold: f4, f8, i1..i8, u1..u8, b1.
    let (kind, size) = match (descr.get(..1), descr.get(1..).map(str::parse::<usize>)) {
        (Some(k @ "f"), Some(Ok(s @ (4 | 8))))
        | (Some(k @ ("i" | "u")), Some(Ok(s @ (1 | 2 | 4 | 8))))
        | (Some(k @ "b"), Some(Ok(s @ 1))) => (k, s),
        _ => {
            return Err(err(&format!(
                "dtype {descr:?} (read: f4, f8, i1-i8, u1-u8, b1)"
            )))
        }
    };
    let raw = bytes(raw).ok_or_else(|| err("data"))?;
    let count = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| err(&format!("shape {shape:?} overflows")))?;
    if count.checked_mul(size) != Some(raw.len()) {
        return Err(err(&format!(
            "{} bytes for shape {shape:?} of {descr}",
            raw.len()
        )));
    }
    let values = raw
        .chunks_exact(size)
        .map(|c| {
            let mut b = c.to_vec();
            if big {
                b.reverse();
            }
            let mut w = [0u8; 8];
            w[..size].copy_from_slice(&b);
            match (kind, size) {
                ("f", 4) => Ok(f32::from_le_bytes([w[0], w[1], w[2], w[3]]) as f64),
                ("f", 8) => Ok(f64::from_le_bytes(w)),
                ("i", _) => {
                    let shift = 64 - 8 * size as u32;
                    Ok(((i64::from_le_bytes(w) << shift) >> shift) as f64)
                }
                ("u" | "b", _) => Ok(u64::from_le_bytes(w) as f64),
                _ => Err(err(&format!("dtype {descr}"))),
            }
        })
        .collect::<Result<Vec<f64>>>()?;
    Ok(Array { shape, values })
}

/// A scipy CSR matrix (its `__dict__`: `_shape`, `data`, `indices`, `indptr`) as a dense
/// row-major array.
fn csr_dense(o: &Obj, path: &Path) -> Result<Array> {
    let err = |w: &str| bad(path, format!("not a scipy CSR matrix: {w}"));
    let v = o.borrow();
    let Value::Object {
        class,
        state: Some(state),
        ..
    } = &*v
    else {
        return Err(err("no state"));
    };
    let name = class.borrow().class_name().unwrap_or_default();
    if !name.ends_with("csr_matrix") {
        return Err(err(&format!("class {name}")));
    }
    let st = state.borrow();
    let Value::Dict(d) = &*st else {
        return Err(err("state"));
    };
    let get = |k: &str| {
        d.iter()
            .find(|(key, _)| bytes(key).as_deref() == Some(k.as_bytes()))
            .map(|(_, v)| v.clone())
    };
    let shape = get("_shape")
        .and_then(|s| tuple(&s))
        .ok_or_else(|| err("_shape"))?;
    let dims: Vec<usize> = shape
        .iter()
        .filter_map(|d| int(d).and_then(|d| usize::try_from(d).ok()))
        .collect();
    let [rows, cols] = dims[..] else {
        return Err(err("_shape"));
    };
    let data = array(&get("data").ok_or_else(|| err("data"))?, path)?;
    let indices = array(&get("indices").ok_or_else(|| err("indices"))?, path)?;
    let indptr = array(&get("indptr").ok_or_else(|| err("indptr"))?, path)?;
    if indptr.values.len() != rows + 1 || data.values.len() != indices.values.len() {
        return Err(err("inconsistent indptr / indices / data"));
    }
    // The dense matrix is allocated from the declared shape: bounded (PubMed's largest is
    // 19,717 x 500), whatever the file claims.
    const MAX_DENSE: usize = 1 << 28;
    if rows.checked_mul(cols).is_none_or(|n| n > MAX_DENSE) {
        return Err(err(&format!(
            "_shape {rows} x {cols} is beyond the {MAX_DENSE} entries this reader makes dense"
        )));
    }
    let mut dense = vec![0.0; rows * cols];
    for r in 0..rows {
        let (a, b) = (indptr.values[r] as usize, indptr.values[r + 1] as usize);
        if a > b || b > data.values.len() {
            return Err(err(&format!("row {r}: indptr {a}..{b}")));
        }
        for k in a..b {
            let c = indices.values[k] as usize;
            if c >= cols {
                return Err(err(&format!("row {r}: column {c} of {cols}")));
            }
            dense[r * cols + c] = data.values[k];
        }
    }
    Ok(Array {
        shape: vec![rows, cols],
        values: dense,
    })
}

/// The adjacency dict (a defaultdict of lists, or a dict): (node, neighbour) pairs.
fn adjacency(o: &Obj, path: &Path) -> Result<Vec<(i64, i64)>> {
    let err = |w: &str| bad(path, format!("not an adjacency dict: {w}"));
    let v = o.borrow();
    let items = match &*v {
        Value::Dict(d) => d.clone(),
        Value::Object { items, .. } => items.clone(),
        _ => return Err(err("another value")),
    };
    let mut pairs = Vec::new();
    for (k, n) in items {
        let k = int(&k).ok_or_else(|| err("a key that is not a node"))?;
        let n = n.borrow();
        let Value::List(l) = &*n else {
            return Err(err("neighbours that are not a list"));
        };
        for m in l {
            pairs.push((
                k,
                int(m).ok_or_else(|| err("a neighbour that is not a node"))?,
            ));
        }
    }
    Ok(pairs)
}

fn read_pickle(dir: &Path, name: &str, part: &str) -> Result<(PathBuf, Obj)> {
    let path = dir.join(format!("ind.{name}.{part}"));
    let data = std::fs::read(&path).map_err(|e| DataError::io(&path, e))?;
    let o = pickle::load(&data).map_err(|e| bad(&path, e))?;
    Ok((path, o))
}

fn argmax_rows(a: &Array, path: &Path) -> Result<Vec<u32>> {
    let [rows, cols] = a.shape[..] else {
        return Err(bad(
            path,
            format!("labels of shape {:?}, expected 2 dimensions", a.shape),
        ));
    };
    Ok((0..rows)
        .map(|r| {
            let row = &a.values[r * cols..(r + 1) * cols];
            // A row without a label (all zeros) gets class 0, as the usual reading does.
            let mut best = 0;
            for (c, v) in row.iter().enumerate() {
                if *v > row[best] {
                    best = c;
                }
            }
            best as u32
        })
        .collect())
}

/// Reads `dir/ind.NAME.*` (for example NAME = "cora").
pub fn load(dir: &Path, name: &str) -> Result<Graph> {
    let (px, x) = read_pickle(dir, name, "x")?;
    let (pallx, allx) = read_pickle(dir, name, "allx")?;
    let (ptx, tx) = read_pickle(dir, name, "tx")?;
    let (pally, ally) = read_pickle(dir, name, "ally")?;
    let (pty, ty) = read_pickle(dir, name, "ty")?;
    let (pg, graph) = read_pickle(dir, name, "graph")?;
    let x = csr_dense(&x, &px)?;
    let n_train = x.shape[0];
    let allx = csr_dense(&allx, &pallx)?;
    // x is allx's first rows (the labelled training nodes).
    if n_train > allx.shape[0] || x.shape[1] != allx.shape[1] {
        return Err(bad(
            &px,
            format!(
                "{} x {} training features, but allx (whose first rows they are) is {} x {}",
                n_train, x.shape[1], allx.shape[0], allx.shape[1]
            ),
        ));
    }
    let tx = csr_dense(&tx, &ptx)?;
    let ally = array(&ally, &pally)?;
    let ty = array(&ty, &pty)?;
    let index_path = dir.join(format!("ind.{name}.test.index"));
    let text = std::fs::read_to_string(&index_path).map_err(|e| DataError::io(&index_path, e))?;
    let test_index: Vec<usize> = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            l.trim().parse().map_err(|_| {
                bad(
                    &index_path,
                    format!("line {}: {l:?} is not a node index", i + 1),
                )
            })
        })
        .collect::<Result<_>>()?;
    let f = allx.shape[1];
    if tx.shape[1] != f || tx.shape[0] != test_index.len() || ty.shape[0] != test_index.len() {
        return Err(bad(
            &ptx,
            format!(
                "{} test rows of {} features for {} test nodes",
                tx.shape[0],
                tx.shape[1],
                test_index.len()
            ),
        ));
    }
    let classes = ally.shape.get(1).copied().unwrap_or(0);
    if ty.shape.get(1) != Some(&classes) || ally.shape[0] != allx.shape[0] {
        return Err(bad(&pally, "labels and features disagree in shape"));
    }
    let mut sorted = test_index.clone();
    sorted.sort_unstable();
    if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1]) {
        return Err(bad(
            &index_path,
            format!("node {} is listed twice (each test node once)", w[0]),
        ));
    }
    // The test nodes are the block after allx: test.index from allx's row count up. Its
    // gaps (CiteSeer's 15 isolated nodes, absent from tx and ty) get zero feature rows and
    // no label, in no split, as Kipf's and PyG's readers do.
    let first = allx.shape[0];
    let block = match (sorted.first(), sorted.last()) {
        (Some(&lo), Some(&hi)) if lo == first => hi - lo + 1,
        (Some(&lo), _) => {
            return Err(bad(
                &index_path,
                format!(
                    "the smallest test node is {lo}, expected {first} (the first node after allx)"
                ),
            ))
        }
        (None, _) => 0,
    };
    if block > (1 << 26) {
        return Err(bad(
            &index_path,
            format!(
                "a test node index of {} ({block} test rows) is beyond any Planetoid graph",
                first + block - 1
            ),
        ));
    }
    let nodes = first + block;
    // Row k of tx belongs to node test_index[k] (the file's order), as Kipf's reader reads
    // it: vstack(allx, tx extended over the block), then features[test_index] =
    // features[sorted(test_index)].
    let mut stacked_f: Vec<f32> = allx.values.iter().map(|&v| v as f32).collect();
    stacked_f.resize(nodes * f, 0.0);
    let mut stacked_l = argmax_rows(&ally, &pally)?;
    stacked_l.resize(nodes, 0);
    let test_labels = argmax_rows(&ty, &pty)?;
    for (i, &node) in sorted.iter().enumerate() {
        stacked_f[node * f..(node + 1) * f]
            .iter_mut()
            .zip(&tx.values[i * f..(i + 1) * f])
            .for_each(|(d, &v)| *d = v as f32);
        stacked_l[node] = test_labels[i];
    }
    let (mut features, mut labels) = (stacked_f.clone(), stacked_l.clone());
    for (&node, &src) in test_index.iter().zip(&sorted) {
        features[node * f..(node + 1) * f].copy_from_slice(&stacked_f[src * f..(src + 1) * f]);
        labels[node] = stacked_l[src];
    }
    let mut edges: Vec<(u32, u32)> = Vec::new();
    for (a, b) in adjacency(&graph, &pg)? {
        let ok = |v: i64| usize::try_from(v).ok().filter(|&v| v < nodes);
        let (Some(a), Some(b)) = (ok(a), ok(b)) else {
            return Err(bad(
                &pg,
                format!("edge ({a}, {b}) names a node outside 0..{nodes}"),
            ));
        };
        if a != b {
            edges.push((a as u32, b as u32));
            edges.push((b as u32, a as u32));
        }
    }
    edges.sort_unstable();
    edges.dedup();
    // The next 500 nodes, as Kipf's reader, but never into the test block.
    let val_end = (n_train + 500).min(first);
    Ok(Graph {
        features,
        num_features: f,
        labels,
        classes,
        edges,
        directed: false,
        train: (0..n_train as u32).collect(),
        validation: (n_train as u32..val_end as u32).collect(),
        test: sorted.iter().map(|&i| i as u32).collect(),
    })
}

/// The pickle fuzz target's work: `data` parsed as a pickle and, what parses, read as each
/// of the Planetoid parts (a numpy array and its row argmax, a CSR matrix made dense, an
/// adjacency dict). Any of them may refuse with an error, none may panic
/// ([`crate::fuzzing::planetoid_pickle`]).
pub(crate) fn fuzz_parts(data: &[u8]) {
    let Ok(o) = pickle::load(data) else {
        return;
    };
    let path = Path::new("fuzz.pickle");
    if let Ok(a) = array(&o, path) {
        let _ = argmax_rows(&a, path);
    }
    if let Ok(a) = csr_dense(&o, path) {
        let _ = argmax_rows(&a, path);
    }
    let _ = adjacency(&o, path);
}
