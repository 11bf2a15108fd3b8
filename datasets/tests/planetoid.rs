//! The raw Planetoid files of Cora read by `planetoid::load`, checked against the converted
//! copy `cora.safetensors` (features, labels, edges, split), and the counts every paper quotes.

mod common;

use common::*;

use contractive_deq_datasets::planetoid;

#[test]
fn cora_raw_files_match_the_converted_copy() {
    let dir = shared().join("planetoid");
    if !present(
        &dir.join("raw/ind.cora.x"),
        "cora_raw_files_match_the_converted_copy",
    ) {
        return;
    }
    let g = planetoid::load(&dir.join("raw"), "cora").unwrap();
    assert_eq!((g.nodes(), g.num_features, g.classes), (2708, 1433, 7));
    assert_eq!(g.edges.len(), 10556);
    assert_eq!(
        (g.train.len(), g.validation.len(), g.test.len()),
        (140, 500, 1000)
    );
    let t = candle_core::safetensors::load(dir.join("cora.safetensors"), &candle_core::Device::Cpu)
        .unwrap();
    let features: Vec<u8> = t["features"].flatten_all().unwrap().to_vec1().unwrap();
    let mine: Vec<u8> = g.features.iter().map(|&v| v as u8).collect();
    assert!(g.features.iter().all(|&v| v == 0.0 || v == 1.0));
    assert_eq!(mine, features, "features");
    let labels: Vec<i64> = t["labels"].to_vec1().unwrap();
    assert_eq!(
        g.labels.iter().map(|&l| l as i64).collect::<Vec<_>>(),
        labels,
        "labels"
    );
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
