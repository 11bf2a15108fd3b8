//! Config errors are one line, the reason first, then where (issue 32, class 12); an
//! override holds one value (class 8).

mod common;

use common::*;

#[test]
fn config_errors_are_one_line_reason_first() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("bad.toml");
    std::fs::write(&cfg, "seed = 1\n[data]\ndataset = \"mnist\"\nfoo = 3\n").unwrap();
    let o = cdeq(&[
        "train",
        "--config",
        s(&cfg),
        "--out",
        s(&dir.path().join("o")),
    ]);
    let e = stderr(&o);
    assert!(!o.status.success(), "{e}");
    assert_eq!(e.trim().lines().count(), 1, "one line: {e}");
    assert!(
        e.starts_with("error: unknown field `foo`"),
        "reason first: {e}"
    );
    assert!(e.contains("bad.toml, line 4, column 1"), "{e}");
    // A value out of range, found by validation: the reason, then the file.
    let good = std::fs::read_to_string(root().join("train/configs/mnist-quick.toml")).unwrap();
    std::fs::write(&cfg, good.replace("epochs = 1\n", "epochs = 0\n")).unwrap();
    let o = cdeq(&[
        "train",
        "--config",
        s(&cfg),
        "--out",
        s(&dir.path().join("o")),
    ]);
    let e = stderr(&o);
    assert!(!o.status.success() && e.trim().lines().count() == 1, "{e}");
    assert!(
        e.starts_with("error: invalid value") && e.contains("bad.toml"),
        "{e}"
    );
}

#[test]
fn an_override_holds_one_value() {
    let dir = tempfile::tempdir().unwrap();
    let o = cdeq(&[
        "train",
        "--config",
        s(&root().join("train/configs/mnist-quick.toml")),
        "--out",
        s(&dir.path().join("o")),
        "--set",
        "train.epochs=1\n[extra]\nfoo=1",
    ]);
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("one TOML value") && e.contains("extra"),
        "{e}"
    );
    assert_eq!(e.trim().lines().count(), 1, "one line: {e}");
}
