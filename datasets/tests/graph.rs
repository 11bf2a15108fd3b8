//! The graph generators and the edge-list folder reader.

use contractive_deq_datasets::graph::{chains, load_folder, random, read_edge_list, ChainsConfig};

#[test]
fn chains_are_ignns_construction_directed_or_undirected() {
    let cfg = ChainsConfig {
        length: 7,
        validation: 60,
        ..Default::default()
    };
    // IGNN's: each chain's 6 links point away from its head (node i sends to i + 1).
    let g = chains(&cfg).unwrap();
    assert!(g.directed);
    assert_eq!(g.edges.len(), 40 * 6);
    assert!(g.edges.iter().all(|&(u, v)| v == u + 1 && u / 7 == v / 7));
    let undirected = chains(&ChainsConfig {
        directed: false,
        ..cfg
    })
    .unwrap();
    assert!(!undirected.directed);
    assert_eq!(
        undirected.edges.len(),
        2 * 40 * 6,
        "both directions of 6 links per chain"
    );
    assert!(undirected
        .edges
        .iter()
        .all(|&(u, v)| (u as i64 - v as i64).abs() == 1 && u / 7 == v / 7));
    assert_eq!(
        (&undirected.features, &undirected.labels, &undirected.train),
        (&g.features, &g.labels, &g.train),
        "only the edges differ"
    );
    let nodes = 2 * 20 * 7;
    assert_eq!(g.nodes(), nodes);
    for chain in 0..40 {
        let head = chain * 7;
        let class = chain / 20;
        let row = &g.features[head * 100..(head + 1) * 100];
        assert_eq!(row.iter().filter(|&&x| x != 0.0).count(), 1);
        assert_eq!(row[class], 1.0);
        assert!((0..7).all(|i| g.labels[head + i] == class as u32));
        assert!(g.features[(head + 1) * 100..(head + 7) * 100]
            .iter()
            .all(|&x| x == 0.0));
    }
    let mut all: Vec<u32> = [g.train.clone(), g.validation.clone(), g.test.clone()].concat();
    assert_eq!(
        (g.train.len(), g.validation.len(), g.test.len()),
        (20, 60, 200)
    );
    all.sort_unstable();
    all.dedup();
    assert_eq!(all.len(), 280, "the split's parts are disjoint");
    assert_eq!(chains(&cfg).unwrap(), g, "seeded");
    assert_ne!(
        chains(&ChainsConfig { seed: 1, ..cfg }).unwrap().train,
        g.train
    );
    assert!(chains(&ChainsConfig {
        length: 1,
        train: 30,
        validation: 5,
        test: 5,
        ..cfg
    })
    .is_ok());
    let e = chains(&ChainsConfig { length: 2, ..cfg }).unwrap_err();
    assert!(e.to_string().contains("fit 80 nodes"), "{e}");
}

#[test]
fn random_graphs_have_about_the_asked_degree() {
    let g = random(20_000, 10, 4, 3, 9).unwrap();
    let mean = g.edges.len() as f64 / g.nodes() as f64;
    assert!((mean - 10.0).abs() < 0.2, "mean degree {mean}");
    assert_eq!(random(20_000, 10, 4, 3, 9).unwrap().edges, g.edges);
    assert!(g.labels.iter().all(|&l| l < 3));
}

#[test]
fn graph_folders_are_read_and_bad_lines_named() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    std::fs::write(
        p.join("edges.txt"),
        "# a triangle and a tail\n0 1\n1,2\n2\t0\n\n3 2\n",
    )
    .unwrap();
    std::fs::write(p.join("labels.txt"), "0\n1\n1\n0\n").unwrap();
    std::fs::write(p.join("train.txt"), "0\n1\n").unwrap();
    std::fs::write(p.join("validation.txt"), "2\n").unwrap();
    std::fs::write(p.join("test.txt"), "3\n").unwrap();
    // A node in two splits is refused, naming both files.
    std::fs::write(p.join("test.txt"), "3\n1\n").unwrap();
    let e = load_folder(p, false).unwrap_err().to_string();
    assert!(
        e.contains("test.txt") && e.contains("node 1") && e.contains("train.txt"),
        "{e}"
    );
    std::fs::write(p.join("test.txt"), "3\n").unwrap();
    let g = load_folder(p, false).unwrap();
    assert_eq!((g.nodes(), g.classes, g.num_features), (4, 2, 1));
    assert_eq!(g.edges.len(), 8);
    assert!(!g.directed);
    // Directed: each line is one edge from its first node to its second.
    let d = load_folder(p, true).unwrap();
    assert!(d.directed);
    assert_eq!(d.edges, vec![(0, 1), (1, 2), (2, 0), (3, 2)]);
    std::fs::write(p.join("features.txt"), "1 2\n3 4\n5 6\n7 8\n").unwrap();
    assert_eq!(
        load_folder(p, false).unwrap().features,
        vec![1., 2., 3., 4., 5., 6., 7., 8.]
    );
    for bad in ["nan", "inf", "-inf"] {
        std::fs::write(p.join("features.txt"), format!("1 2\n3 {bad}\n5 6\n7 8\n")).unwrap();
        let e = load_folder(p, false).unwrap_err().to_string();
        assert!(
            e.contains("features.txt") && e.contains("finite"),
            "{bad}: {e}"
        );
    }
    std::fs::write(p.join("features.txt"), "1 2\n3\n5 6\n7 8\n").unwrap();
    assert!(load_folder(p, false)
        .unwrap_err()
        .to_string()
        .contains("features.txt"));
    std::fs::remove_file(p.join("features.txt")).unwrap();
    std::fs::write(p.join("edges.txt"), "0 1\n1 x\n").unwrap();
    let e = read_edge_list(&p.join("edges.txt"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("edges.txt") && e.contains("line 2") && e.contains("\"x\""),
        "{e}"
    );
    std::fs::write(p.join("edges.txt"), "0 9\n").unwrap();
    assert!(load_folder(p, false)
        .unwrap_err()
        .to_string()
        .contains("edge (0, 9)"));
}
