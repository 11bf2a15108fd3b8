//! `cdeq certify --matrix` / `--search`: matrices from safetensors and .npy files, one
//! JSON line per sample and condition, the summary per condition, and clear errors on bad
//! files; and `--search` on a committed checkpoint.

mod common;

use candle_core::{Device, Tensor};
use common::{cdeq, mnist, root, s, stderr};

fn json(o: &std::process::Output) -> serde_json::Value {
    assert!(o.status.success(), "{}", stderr(o));
    serde_json::from_slice(&o.stdout).unwrap()
}

fn condition<'a>(r: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    r["conditions"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["condition"] == name)
        .unwrap()
}

#[test]
fn matrices_from_files_are_searched_and_reported() {
    let dir = tempfile::tempdir().unwrap();
    // Three 3 x 3 matrices: 0.3 I (every condition: c = 0.7, rho = 0.3), the paper's
    // LDS counterexample padded (no fr_cts_mone), 2 I (nothing).
    let mut data = vec![0f64; 27];
    for i in 0..3 {
        data[i * 4] = 0.3;
        data[18 + i * 4] = 2.0;
    }
    data[9 + 1] = 4.0;
    data[9 + 3] = -4.0;
    let t = Tensor::from_vec(data, (3, 3, 3), &Device::Cpu).unwrap();
    let st = dir.path().join("w.safetensors");
    t.save_safetensors("w", &st).unwrap();
    let out = dir.path().join("lines.jsonl");
    // Two of the three are certified under no condition: exit status 1, the report printed.
    let o = cdeq(&["certify", "--matrix", s(&st), "--output", s(&out), "--json"]);
    assert!(!o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("2 of 3 matrices"), "{}", stderr(&o));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(r["uncertified"], 2);
    assert_eq!(r["samples"], 3);
    assert_eq!(r["n"], 3);
    for name in ["fr_cts_mone", "h_disc_cone"] {
        assert_eq!(condition(&r, name)["certified"], 1, "{name}: {r}");
    }
    let c = condition(&r, "fr_cts_mone");
    assert!(
        (c["rate"]["max"].as_f64().unwrap() - 0.7).abs() < 1e-3,
        "{c}"
    );
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&out)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 3 * 8);
    // 0.3 I is certified by every condition; the skew-dominated and the 2 I samples by none.
    for l in &lines {
        assert_eq!(l["certified"], l["sample"] == 0, "{l}");
    }
    // The same first matrix as .npy, one condition.
    let npy = dir.path().join("w.npy");
    t.get(0).unwrap().write_npy(&npy).unwrap();
    let r = json(&cdeq(&[
        "certify",
        "--matrix",
        s(&npy),
        "--conditions",
        "fr_disc_mone",
        "--json",
    ]));
    let c = condition(&r, "fr_disc_mone");
    assert_eq!(c["certified"], 1);
    assert!(
        (c["rate"]["min"].as_f64().unwrap() - 0.3).abs() < 1e-3,
        "{c}"
    );
}

#[test]
fn bad_files_and_conditions_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let rect = dir.path().join("rect.npy");
    Tensor::zeros((2, 3), candle_core::DType::F64, &Device::Cpu)
        .unwrap()
        .write_npy(&rect)
        .unwrap();
    let o = cdeq(&["certify", "--matrix", s(&rect)]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("rect.npy") && stderr(&o).contains("[2, 3]"),
        "{}",
        stderr(&o)
    );
    let two = dir.path().join("two.safetensors");
    let z = Tensor::zeros((2, 2), candle_core::DType::F64, &Device::Cpu).unwrap();
    candle_core::safetensors::save(
        &[("a".to_string(), z.clone()), ("b".to_string(), z)]
            .into_iter()
            .collect(),
        &two,
    )
    .unwrap();
    let o = cdeq(&["certify", "--matrix", s(&two)]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("--tensor") && stderr(&o).contains("\"b\""),
        "{}",
        stderr(&o)
    );
    let o = cdeq(&[
        "certify",
        "--matrix",
        s(&two),
        "--tensor",
        "a",
        "--conditions",
        "fr_mone",
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("fr_mone") && stderr(&o).contains("fr_cts_mone"),
        "{}",
        stderr(&o)
    );
    // A header of 2^32 x 2^32 (and no data): refused, no panic; a matrix past the size
    // limit: refused with the measured cost.
    let huge = dir.path().join("huge.npy");
    let header = "{'descr': '<f8', 'fortran_order': False, 'shape': (4294967296, 4294967296), }";
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    let padded = format!("{header:<117}\n");
    bytes.extend((padded.len() as u16).to_le_bytes());
    bytes.extend(padded.as_bytes());
    std::fs::write(&huge, bytes).unwrap();
    let o = cdeq(&["certify", "--matrix", s(&huge)]);
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("huge.npy") && !e.contains("panicked"),
        "{e}"
    );
    let big = dir.path().join("big.npy");
    Tensor::zeros((300, 300), candle_core::DType::F64, &Device::Cpu)
        .unwrap()
        .write_npy(&big)
        .unwrap();
    let o = cdeq(&["certify", "--matrix", s(&big)]);
    assert!(
        !o.status.success() && stderr(&o).contains("limit of 256"),
        "{}",
        stderr(&o)
    );
    let o = cdeq(&["certify", "--search"]);
    assert!(!o.status.success(), "neither --checkpoint nor --matrix");
    let ck = root().join("results/mnist/best");
    let o = cdeq(&["certify", "--checkpoint", s(&ck), "--output", "x.jsonl"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--search"), "{}", stderr(&o));
}

/// `cdeq certify --search` on the committed MNIST checkpoint, with more arguments.
fn search_mnist(extra: &[&str]) -> std::process::Output {
    let checkpoint = root().join("results/mnist/best");
    let data = mnist();
    let mut args = vec![
        "certify",
        "--checkpoint",
        s(&checkpoint),
        "--data-dir",
        s(&data),
        "--search",
    ];
    args.extend_from_slice(extra);
    cdeq(&args)
}

#[test]
fn search_on_a_trained_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let saved = dir.path().join("w.npy");
    let conditions = "fr_cts_mone,fr_cts_cone,h_cts_mone";
    let r = json(&search_mnist(&[
        "--conditions",
        conditions,
        "--limit",
        "2",
        "--save-matrices",
        s(&saved),
        "--json",
    ]));
    assert_eq!(r["samples"], 2);
    // The model is S-contracting by construction: the search must certify it, at least at
    // its configured rate c = 0.01; its W has a norm far above 1, so no CONE certificate.
    let c = condition(&r, "fr_cts_mone");
    assert_eq!(c["certified"], 2, "{c}");
    assert!(c["rate"]["min"].as_f64().unwrap() >= 0.01, "{c}");
    assert_eq!(condition(&r, "fr_cts_cone")["certified"], 0);
    // Hopfield MONE has the firing-rate rate of the same W (the conjugacy theorem).
    let h = condition(&r, "h_cts_mone");
    assert_eq!(h["certified"], 2, "{h}");
    // Equal in exact arithmetic; each rate is the one its own proven LMI gives, so the two
    // bisections may part by rounding (6e-5 measured), well inside the search's 1e-4.
    for k in ["min", "median", "max"] {
        let (a, b) = (
            h["rate"][k].as_f64().unwrap(),
            c["rate"][k].as_f64().unwrap(),
        );
        assert!((a - b).abs() <= 1e-4 * b.abs().max(1.0), "{k}: {h} vs {c}");
    }
    // The saved W(u) reproduce the search without the model or the data.
    let w = Tensor::read_npy(&saved).unwrap();
    assert_eq!(w.dims(), &[2, 32, 32]);
    let again = json(&cdeq(&[
        "certify",
        "--matrix",
        s(&saved),
        "--conditions",
        conditions,
        "--json",
    ]));
    assert_eq!(again["conditions"][0]["rate"], r["conditions"][0]["rate"]);
    // Only to .npy.
    let txt = dir.path().join("w.txt");
    let o = search_mnist(&["--limit", "1", "--save-matrices", s(&txt)]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("expected a .npy file"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn the_npy_reader_checks_the_header_against_the_file_and_survives_mutations() {
    use contractive_deq_train::search::{fuzz_matrices, load_matrices};
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("w.npy");
    (Tensor::eye(4, candle_core::DType::F64, &Device::Cpu).unwrap() * -1.0)
        .unwrap()
        .unsqueeze(0)
        .unwrap()
        .repeat((2, 1, 1))
        .unwrap()
        .write_npy(&good)
        .unwrap();
    let (ws, n) = load_matrices(&good, None).unwrap();
    assert_eq!((ws.len(), n, ws[1][5]), (2, 4, -1.0));
    let bytes = std::fs::read(&good).unwrap();
    // A header that declares a 100,000 x 100,000 matrix (80 GB) over 16 values: refused by
    // the check, before any reader allocates.
    let header = "{'descr': '<f8', 'fortran_order': False, 'shape': (100000, 100000), }";
    let mut lie = b"\x93NUMPY\x01\x00".to_vec();
    let padded = format!("{header:<117}\n");
    lie.extend((padded.len() as u16).to_le_bytes());
    lie.extend(padded.as_bytes());
    lie.extend(&bytes[bytes.len() - 16 * 8..]);
    let p = dir.path().join("lie.npy");
    std::fs::write(&p, &lie).unwrap();
    let e = format!("{:#}", load_matrices(&p, None).unwrap_err());
    assert!(
        e.contains("lie.npy")
            && e.contains("declares 80000000000 bytes")
            && e.contains("holds 128"),
        "{e}"
    );
    // Mutations (byte flips, truncations, repeats) and random bytes: errors, never a panic.
    let mut seed = 11u64;
    let mut next = || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (seed >> 33) as usize
    };
    for _ in 0..1500 {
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
                let piece = m[i..(i + 1 + next() % 16).min(m.len())].to_vec();
                m.splice(i..i, piece);
            }
        }
        fuzz_matrices(&m);
    }
    for len in 0..200 {
        let junk: Vec<u8> = (0..len).map(|_| next() as u8).collect();
        fuzz_matrices(&[&b"\x93NUMPY\x01\x00"[..], &junk].concat());
    }
}
