//! The raw Planetoid files of Cora and CiteSeer read by `planetoid::load`, checked against
//! the converted copies `cora.safetensors` and `citeseer.safetensors` (features, labels,
//! edges, split), and the counts every paper quotes.

mod common;

use common::*;

use contractive_deq_datasets::planetoid;

/// Reads `name` from the raw files and compares it with its converted copy; returns the
/// graph (None when the data are absent).
fn matches_the_converted_copy(
    name: &str,
    counts: (usize, usize, usize, usize),
    splits: (usize, usize, usize),
) -> Option<planetoid::Graph> {
    let dir = shared().join("planetoid");
    if !present(
        &dir.join(format!("raw/ind.{name}.x")),
        &format!("{name}_raw_files_match_the_converted_copy"),
    ) {
        return None;
    }
    let g = planetoid::load(&dir.join("raw"), name).unwrap();
    assert_eq!(
        (g.nodes(), g.num_features, g.classes, g.edges.len()),
        counts
    );
    assert_eq!((g.train.len(), g.validation.len(), g.test.len()), splits);
    let t = candle_core::safetensors::load(
        dir.join(format!("{name}.safetensors")),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let features: Vec<u8> = t["features"].flatten_all().unwrap().to_vec1().unwrap();
    let mine: Vec<u8> = g.features.iter().map(|&v| v as u8).collect();
    assert!(g.features.iter().all(|&v| v == 0.0 || v == 1.0));
    assert_eq!(mine, features, "features");
    // The copy marks nodes without a label -1; the loader gives them class 0, in no split.
    let labels: Vec<i64> = t["labels"].to_vec1().unwrap();
    for (i, (&mine, &theirs)) in g.labels.iter().zip(&labels).enumerate() {
        if theirs < 0 {
            assert_eq!(mine, 0, "node {i}");
            let i = i as u32;
            assert!(!g.train.contains(&i) && !g.validation.contains(&i) && !g.test.contains(&i));
        } else {
            assert_eq!(mine as i64, theirs, "label of node {i}");
        }
    }
    let ei: Vec<Vec<i64>> = t["edge_index"].to_vec2().unwrap();
    let edges: Vec<(u32, u32)> = ei[0]
        .iter()
        .zip(&ei[1])
        .map(|(&a, &b)| (a as u32, b as u32))
        .collect();
    assert_eq!(g.edges, edges, "edges");
    for (mask, nodes) in [
        ("train_mask", &g.train),
        ("val_mask", &g.validation),
        ("test_mask", &g.test),
    ] {
        let m: Vec<u8> = t[mask].to_vec1().unwrap();
        let from_mask: Vec<u32> = (0..m.len() as u32)
            .filter(|&i| m[i as usize] == 1)
            .collect();
        assert_eq!(&from_mask, nodes, "{mask}");
    }
    Some(g)
}

#[test]
fn cora_raw_files_match_the_converted_copy() {
    matches_the_converted_copy("cora", (2708, 1433, 7, 10556), (140, 500, 1000));
}

#[test]
fn citeseer_raw_files_match_the_converted_copy() {
    // CiteSeer's test.index has gaps: 15 isolated nodes without a row in tx / ty.
    let Some(g) = matches_the_converted_copy("citeseer", (3327, 3703, 6, 9104), (120, 500, 1000))
    else {
        return;
    };
    let f = g.num_features;
    let empty = (0..g.nodes())
        .filter(|&i| g.features[i * f..(i + 1) * f].iter().all(|&v| v == 0.0))
        .count();
    assert!(empty >= 15, "{empty} nodes without features");
}

#[test]
fn a_test_node_listed_twice_is_an_error() {
    let dir = shared().join("planetoid/raw");
    if !present(
        &dir.join("ind.cora.x"),
        "a_test_node_listed_twice_is_an_error",
    ) {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    for part in ["x", "y", "tx", "ty", "allx", "ally", "graph"] {
        let name = format!("ind.cora.{part}");
        std::fs::copy(dir.join(&name), tmp.path().join(&name)).unwrap();
    }
    let index = std::fs::read_to_string(dir.join("ind.cora.test.index")).unwrap();
    let mut lines: Vec<&str> = index.lines().collect();
    lines[1] = lines[0];
    std::fs::write(tmp.path().join("ind.cora.test.index"), lines.join("\n")).unwrap();
    let e = planetoid::load(tmp.path(), "cora").unwrap_err().to_string();
    assert!(e.contains("test.index") && e.contains("twice"), "{e}");
}

#[test]
fn truncated_and_foreign_pickles_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    for part in ["x", "y", "tx", "ty", "allx", "ally", "graph"] {
        std::fs::write(
            dir.path().join(format!("ind.toy.{part}")),
            b"\x80\x02K\x05.",
        )
        .unwrap();
    }
    std::fs::write(dir.path().join("ind.toy.test.index"), "0\n").unwrap();
    let e = planetoid::load(dir.path(), "toy").unwrap_err().to_string();
    assert!(e.contains("ind.toy.x") && e.contains("CSR"), "{e}");
    std::fs::write(dir.path().join("ind.toy.x"), b"\x80\x02]q\x00(K\x01").unwrap();
    let e = planetoid::load(dir.path(), "toy").unwrap_err().to_string();
    assert!(e.contains("ind.toy.x") && e.contains("truncated"), "{e}");
    std::fs::write(dir.path().join("ind.toy.x"), b"\x80\x04.").unwrap();
    let e = planetoid::load(dir.path(), "toy").unwrap_err().to_string();
    assert!(e.contains("protocol 4"), "{e}");
    // Random bytes never panic.
    let mut seed = 7u64;
    for _ in 0..2000 {
        let len = (seed % 64) as usize;
        let bytes: Vec<u8> = (0..len)
            .map(|_| {
                seed = seed
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (seed >> 56) as u8
            })
            .collect();
        let _ = contractive_deq_datasets::pickle::load(&[&b"\x80\x02"[..], &bytes].concat());
    }
}

#[test]
fn a_pickle_nested_a_million_deep_is_freed_without_overflowing_the_stack() {
    // A million empty lists, each appended into the one below: a list nested 10^6 deep.
    let depth = 1_000_000;
    let mut p = b"\x80\x02".to_vec();
    p.extend(std::iter::repeat_n(b']', depth));
    p.extend(std::iter::repeat_n(b'a', depth - 1));
    p.push(b'.');
    let v = contractive_deq_datasets::pickle::load(&p).unwrap();
    drop(v);
}

/// A numpy array pickle of one element of dtype `descr` with `raw` as its data, as numpy's
/// `_reconstruct` writes it (protocol 2).
fn numpy_pickle(descr: &[u8], raw: &[u8]) -> Vec<u8> {
    let mut p =
        b"\x80\x02cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85U\x01b\x87R"
            .to_vec();
    p.extend(b"(K\x01K\x01\x85cnumpy\ndtype\nU");
    p.push(descr.len() as u8);
    p.extend(descr);
    p.extend(b"K\x00K\x01\x87R(K\x03U\x01<NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb\x89U");
    p.push(raw.len() as u8);
    p.extend(raw);
    p.extend(b"tb.");
    p
}

#[test]
fn unknown_numpy_dtypes_are_errors_not_panics() {
    let dir = shared().join("planetoid/raw");
    if !present(
        &dir.join("ind.cora.x"),
        "unknown_numpy_dtypes_are_errors_not_panics",
    ) {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    for part in ["x", "y", "tx", "allx", "ally", "graph", "test.index"] {
        let name = format!("ind.cora.{part}");
        std::fs::copy(dir.join(&name), tmp.path().join(&name)).unwrap();
    }
    // A 16-byte float (its size matches the data, so only the dtype is wrong), an empty
    // descr, a multi-byte first character, a zero size.
    for (descr, raw) in [
        (&b"f16"[..], vec![0u8; 16]),
        (&b""[..], vec![]),
        ("\u{e9}8".as_bytes(), vec![0u8; 8]),
        (&b"i0"[..], vec![]),
    ] {
        std::fs::write(tmp.path().join("ind.cora.ty"), numpy_pickle(descr, &raw)).unwrap();
        let e = planetoid::load(tmp.path(), "cora").unwrap_err().to_string();
        assert!(
            e.contains("ind.cora.ty") && e.contains("dtype"),
            "{descr:?}: {e}"
        );
    }
}

/// `tests/fixtures/planetoid/` (written by its make.py).
fn fixtures() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/planetoid")
}

#[test]
fn pubmeds_format_reads_with_float_features_and_the_releases_irregularities() {
    let g = planetoid::load(&fixtures(), "pubtoy").unwrap();
    let (f, c) = (6, 3);
    assert_eq!((g.nodes(), g.num_features, g.classes), (30, f, c));
    // make.py's TF-IDF rows, as f32, for every node but the gap.
    for node in (0..30).filter(|&n| n != 26) {
        let mut want = vec![0f32; f];
        want[(node * 7 + 3) % f] = (0.125 / (1.0 + node as f64)) as f32;
        want[node % f] = (0.05 + 0.01 * node as f64) as f32;
        assert_eq!(
            &g.features[node * f..(node + 1) * f],
            &want[..],
            "node {node}"
        );
        assert_eq!(g.labels[node], (node % c) as u32, "node {node}");
    }
    // Node 26 has no row in tx / ty: zero features, in no split.
    assert!(g.features[26 * f..27 * f].iter().all(|&v| v == 0.0));
    assert_eq!(g.train, (0..3).collect::<Vec<u32>>());
    // The next 500 nodes, but never into the test block (which starts at node 20).
    assert_eq!(g.validation, (3..20).collect::<Vec<u32>>());
    assert_eq!(g.test, vec![20, 21, 22, 23, 24, 25, 27, 28, 29]);
    // Both directions once, no self-loop: (0, 1) was listed twice, (0, 5) both ways.
    assert_eq!(g.edges.iter().filter(|e| **e == (0, 1)).count(), 1);
    assert!(g.edges.contains(&(1, 0)) && g.edges.contains(&(5, 0)));
    assert!(g
        .edges
        .iter()
        .all(|(a, b)| a != b && g.edges.contains(&(*b, *a))));
}

#[test]
fn training_features_with_more_rows_than_allx_are_refused_naming_x() {
    let tmp = tempfile::tempdir().unwrap();
    for part in ["x", "y", "tx", "ty", "allx", "ally", "graph", "test.index"] {
        let name = format!("ind.pubtoy.{part}");
        std::fs::copy(fixtures().join(&name), tmp.path().join(&name)).unwrap();
    }
    // x and allx swapped: 20 training rows, allx 3.
    let p = |s: &str| tmp.path().join(format!("ind.pubtoy.{s}"));
    std::fs::copy(fixtures().join("ind.pubtoy.allx"), p("x")).unwrap();
    std::fs::copy(fixtures().join("ind.pubtoy.x"), p("allx")).unwrap();
    std::fs::copy(fixtures().join("ind.pubtoy.y"), p("ally")).unwrap();
    let e = planetoid::load(tmp.path(), "pubtoy")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("ind.pubtoy.x") && e.contains("20 x 6 training features"),
        "{e}"
    );
}

/// The pickle fuzz target's entry point on mutations of the fixture's eight parts and on
/// random bytes: errors, never a panic.
#[test]
fn the_pickle_reader_survives_mutated_and_random_pickles() {
    let mut seed = 5u64;
    let mut next = || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (seed >> 33) as usize
    };
    for part in ["x", "y", "tx", "ty", "allx", "ally", "graph"] {
        let bytes = std::fs::read(fixtures().join(format!("ind.pubtoy.{part}"))).unwrap();
        contractive_deq_datasets::fuzzing::planetoid_pickle(&bytes);
        for _ in 0..400 {
            let mut m = bytes.clone();
            match next() % 3 {
                0 => {
                    for _ in 0..1 + next() % 4 {
                        let i = next() % m.len();
                        m[i] = next() as u8;
                    }
                }
                1 => m.truncate(next() % m.len()),
                _ => {
                    let i = next() % m.len();
                    let piece = m[i..(i + 1 + next() % 24).min(m.len())].to_vec();
                    m.splice(i..i, piece);
                }
            }
            contractive_deq_datasets::fuzzing::planetoid_pickle(&m);
        }
    }
    for len in 0..300 {
        let junk: Vec<u8> = (0..len).map(|_| next() as u8).collect();
        contractive_deq_datasets::fuzzing::planetoid_pickle(&[&b"\x80\x02"[..], &junk].concat());
    }
}
