//! `apprentice demo` end to end, small: the server, workers and (for the other expert kinds)
//! the expert service or simulated person all run, and the CSV and SVG come out.

use apprentice::demo::{self, DemoArgs, DemoExpert};

fn small(dir: &std::path::Path, expert: DemoExpert) -> DemoArgs {
    DemoArgs {
        data_dir: dir.join("data"),
        out: dir.join("out"),
        iterations: 2,
        episodes_per_iteration: 2,
        workers_per_run: 1,
        evaluation_episodes: 2,
        seed: 1,
        track_seed: 1,
        lambda: 0.01,
        expert,
        label_delay_ms: 0,
    }
}

async fn run_and_read(expert: DemoExpert) -> Vec<Vec<String>> {
    let dir = tempfile::tempdir().expect("temp dir");
    demo::run(small(dir.path(), expert))
        .await
        .expect("the demo completes");
    let svg =
        std::fs::read_to_string(dir.path().join("out/falls_per_lap.svg")).expect("an SVG plot");
    assert!(svg.starts_with("<svg") && svg.contains("DAgger"));
    let csv = std::fs::read_to_string(dir.path().join("out/falls_per_lap.csv")).expect("a CSV");
    csv.lines()
        .skip(1)
        .map(|l| l.split(',').map(String::from).collect())
        .collect()
}

/// Rows by algorithm: (iteration, dataset size, falls per lap).
fn rows(table: &[Vec<String>], algorithm: &str) -> Vec<(u32, u64, f64)> {
    table
        .iter()
        .filter(|r| r[0] == algorithm)
        .map(|r| {
            (
                r[1].parse().expect("iteration"),
                r[3].parse().expect("size"),
                r[4].parse().expect("falls"),
            )
        })
        .collect()
}

#[tokio::test]
async fn the_demo_compares_bc_and_dagger_at_the_same_label_budget() {
    let table = run_and_read(DemoExpert::Worker).await;
    let (bc, dagger) = (rows(&table, "BC"), rows(&table, "DAgger"));
    assert_eq!(bc.len(), 2);
    assert_eq!(dagger.len(), 2);
    for (b, d) in bc.iter().zip(&dagger) {
        assert_eq!(b.1, d.1, "the same number of labels at every iteration");
    }
    assert_eq!(
        bc[0].2, dagger[0].2,
        "iteration 1 is behaviour cloning for both (beta_1 = 1)"
    );
    assert!(
        dagger[1].2 < bc[1].2,
        "after one DAgger iteration the learner falls less: {dagger:?} vs {bc:?}"
    );
}

#[tokio::test]
async fn the_demo_runs_with_labels_from_a_webhook_and_from_a_simulated_person() {
    let worker = run_and_read(DemoExpert::Worker).await;
    for expert in [DemoExpert::Webhook, DemoExpert::HumanSim] {
        let table = run_and_read(expert).await;
        // The expert outside the worker labels from the simulator state the worker sent, so
        // the runs see the same labels and land on the same numbers.
        let (ours, theirs) = (rows(&worker, "DAgger"), rows(&table, "DAgger"));
        assert!(!ours.is_empty(), "the worker's table has DAgger rows");
        assert_eq!(
            ours.len(),
            theirs.len(),
            "{expert:?}: DAgger iterations {ours:?} vs {theirs:?}"
        );
        for (a, b) in ours.iter().zip(theirs) {
            assert_eq!(a.1, b.1, "{expert:?}: dataset sizes");
            assert!(
                (a.2 - b.2).abs() < 0.5,
                "{expert:?}: falls per lap {a:?} vs {b:?}"
            );
        }
    }
}
