//! D as a LeRobotDataset through the real server: `export dataset` over gRPC into a folder,
//! the same files in the HTTP tar, `import dataset` of the export into another run (the same
//! transitions come back), and the refusals of bad requests.

use std::collections::BTreeMap;
use std::path::Path;

use apprentice::ops::dataset::{
    export_dataset, import_dataset, ExportDatasetArgs, ImportDatasetArgs, ImportKind, ServerArgs,
};
use apprentice::proto as pb;
use apprentice::store::codec::decode_f32s;

use crate::common::*;

const DIM: u32 = 3;

/// A run with three episodes from two workers whose batches interleave, one step in five
/// unlabeled; returns the run's id and the steps in the order the export writes them:
/// episode by episode (in the order they began), each step with whether it was labeled.
async fn run_with_episodes(app: &TestApp) -> (String, Vec<Vec<(pb::Step, bool)>>) {
    let run = create_run(app, continuous_spec(DIM, 10_000, 1)).await;
    let (a, b) = (
        open_session(app, &run.id).await.session_id,
        open_session(app, &run.id).await.session_id,
    );
    let unlabel = |mut steps: Vec<pb::Step>| -> Vec<(pb::Step, bool)> {
        steps
            .iter_mut()
            .enumerate()
            .map(|(k, step)| {
                let labeled = k % 5 != 3;
                if !labeled {
                    step.expert_label = None;
                }
                (step.clone(), labeled)
            })
            .collect()
    };
    let mut a0 = unlabel(steps(0, 0, 12, DIM, 1));
    let b0 = unlabel(steps(0, 0, 9, DIM, 1));
    let mut a1 = unlabel(steps(1, 0, 7, DIM, 1));
    a0.last_mut().expect("steps").0.done = true;
    a1.last_mut().expect("steps").0.done = true;
    let only = |s: &[(pb::Step, bool)]| s.iter().map(|(s, _)| s.clone()).collect::<Vec<_>>();
    // Session a's first half, b's episode, a's second half and its next episode.
    for (session, sequence, part) in [
        (&a, 1, only(&a0[..6])),
        (&b, 1, only(&b0)),
        (&a, 2, only(&a0[6..])),
        (&a, 3, only(&a1)),
    ] {
        let acks = stream(app, vec![batch(session, sequence, part)]).await;
        assert!(acks.iter().all(|a| a.is_ok()), "{acks:?}");
    }
    (run.id, vec![a0, b0, a1])
}

fn server(app: &TestApp) -> ServerArgs {
    ServerArgs {
        server: app.server.grpc_url(),
        tls: Default::default(),
    }
}

fn export_args(app: &TestApp, run: &str, out: &Path) -> ExportDatasetArgs {
    ExportDatasetArgs {
        run: run.to_string(),
        out: out.to_path_buf(),
        fps: None,
        server: server(app),
    }
}

fn files_under(root: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut files = BTreeMap::new();
    let mut folders = vec![root.to_path_buf()];
    while let Some(folder) = folders.pop() {
        for entry in std::fs::read_dir(&folder).expect("a folder") {
            let path = entry.expect("an entry").path();
            if path.is_dir() {
                folders.push(path);
            } else {
                let name = path.strip_prefix(root).expect("under root").display();
                files.insert(name.to_string(), std::fs::read(&path).expect("a file"));
            }
        }
    }
    files
}

#[tokio::test]
async fn export_then_import_gives_the_same_transitions() {
    let dir = tempfile::tempdir().expect("tempdir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let (run, episodes) = run_with_episodes(&app).await;
    let out = dir.path().join("exports").join("dagger");
    let written = export_dataset(&export_args(&app, &run, &out), Some(ADMIN_TOKEN))
        .await
        .expect("the export");
    assert_eq!((written.episodes, written.frames), (3, 28));
    let files = files_under(&out);
    for path in [
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
    ] {
        assert!(files.contains_key(path), "{path} in {:?}", files.keys());
    }
    assert_eq!(files.len(), 5, "{:?}", files.keys());
    let info: serde_json::Value = serde_json::from_slice(&files["meta/info.json"]).expect("JSON");
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(
        (
            info["total_episodes"].as_u64(),
            info["total_frames"].as_u64()
        ),
        (Some(3), Some(28))
    );
    assert_eq!(info["fps"], 10);
    assert_eq!(
        info["features"]["observation.state"]["shape"],
        serde_json::json!([3])
    );
    let stats: serde_json::Value = serde_json::from_slice(&files["meta/stats.json"]).expect("JSON");
    assert_eq!(stats["labeled"]["count"], serde_json::json!([28]));
    // 5 of the 28 steps are unlabeled (the 4th and 9th of each episode, where there is one).
    let unlabeled = episodes.iter().flatten().filter(|(_, l)| !l).count();
    let labeled_mean = stats["labeled"]["mean"][0].as_f64().expect("a mean");
    assert!((labeled_mean - (28 - unlabeled) as f64 / 28.0).abs() < 1e-9);
    // No partial folder is left beside the export.
    let beside: Vec<_> = std::fs::read_dir(out.parent().expect("a parent"))
        .expect("a folder")
        .map(|e| e.expect("an entry").file_name())
        .collect();
    assert_eq!(beside, [std::ffi::OsString::from("dagger")]);

    // Imported into a run of the same spec as expert demonstrations.
    let copy = create_run(&app, continuous_spec(DIM, 10_000, 1)).await;
    let imported = import_dataset(
        &ImportDatasetArgs {
            run: copy.id.clone(),
            kind: ImportKind::Expert,
            name: None,
            dir: out.clone(),
            server: server(&app),
        },
        Some(ADMIN_TOKEN),
    )
    .await
    .expect("the import");
    assert_eq!(imported.name, "dagger");
    assert_eq!(imported.transitions, (28 - unlabeled) as u64);
    assert_eq!(imported.unlabeled_rows, unlabeled as u64);
    assert_eq!(imported.episodes, 3);

    if on_postgres("export_then_import_gives_the_same_transitions") {
        return;
    }
    let TestDb::Sqlite(db) = app.database().await else {
        unreachable!("on SQLite")
    };
    let rows: Vec<(i64, i64, Vec<u8>, Vec<u8>)> = sqlx::query_as(
        "SELECT episode, t, observation, action FROM dataset_rows ORDER BY episode, t",
    )
    .fetch_all(&db)
    .await
    .expect("the dataset's rows");
    let stored: Vec<(u64, u32, Vec<f32>, Vec<f32>)> = rows
        .into_iter()
        .map(|(episode, t, observation, action)| {
            (
                episode as u64,
                t as u32,
                decode_f32s(&observation).expect("f32s"),
                decode_f32s(&action).expect("f32s"),
            )
        })
        .collect();
    let expected: Vec<(u64, u32, Vec<f32>, Vec<f32>)> = episodes
        .iter()
        .enumerate()
        .flat_map(|(e, steps)| {
            steps
                .iter()
                .enumerate()
                .filter(|(_, (_, labeled))| *labeled)
                .map(move |(t, (step, _))| {
                    let label = step.expert_label.as_ref().expect("a label");
                    (
                        e as u64,
                        t as u32,
                        step.observation.clone(),
                        label.values.clone(),
                    )
                })
        })
        .collect();
    assert_eq!(stored, expected);
}

#[tokio::test]
async fn the_tar_download_holds_the_files_of_the_export() {
    let dir = tempfile::tempdir().expect("tempdir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let (run, _) = run_with_episodes(&app).await;
    let out = dir.path().join("export");
    export_dataset(&export_args(&app, &run, &out), Some(ADMIN_TOKEN))
        .await
        .expect("the export");
    let response = http()
        .get(format!(
            "{}/v1/runs/{run}/dataset.tar",
            app.server.http_url()
        ))
        .send()
        .await
        .expect("a response");
    assert_eq!(response.status(), 200);
    assert_eq!(response.headers()["content-type"], "application/x-tar");
    let body = response.bytes().await.expect("the tar");
    let mut archive = tar::Archive::new(&body[..]);
    let mut names = Vec::new();
    let mut received = BTreeMap::new();
    for entry in archive.entries().expect("entries") {
        let mut entry = entry.expect("an entry");
        let name = entry.path().expect("a path").display().to_string();
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut entry, &mut bytes).expect("its bytes");
        let name = name
            .strip_prefix(&format!("{run}/"))
            .expect("under the run's folder")
            .to_string();
        names.push(name.clone());
        received.insert(name, bytes);
    }
    assert_eq!(names.last().map(String::as_str), Some("meta/info.json"));
    assert_eq!(received, files_under(&out));
}

#[tokio::test]
async fn bad_exports_and_imports_are_refused_and_leave_nothing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let (run, _) = run_with_episodes(&app).await;

    // An unknown run, over gRPC and HTTP.
    let out = dir.path().join("nowhere");
    let err = export_dataset(&export_args(&app, "run-nope", &out), Some(ADMIN_TOKEN))
        .await
        .expect_err("no such run");
    assert!(format!("{err:#}").contains("run-nope"), "{err:#}");
    assert!(!out.exists());
    let base = app.server.http_url();
    let response = http()
        .get(format!("{base}/v1/runs/run-nope/dataset.tar"))
        .send()
        .await
        .expect("a response");
    assert_eq!(response.status(), 404);
    // A frame rate out of range names the field.
    let response = http()
        .get(format!("{base}/v1/runs/{run}/dataset.tar?fps=0"))
        .send()
        .await
        .expect("a response");
    assert_eq!(response.status(), 400);
    let body: serde_json::Value = response.json().await.expect("JSON");
    assert_eq!(body["field"], "fps", "{body}");
    // A run with no steps yet has nothing to export.
    let empty = create_run(&app, continuous_spec(DIM, 10_000, 1)).await;
    let err = export_dataset(&export_args(&app, &empty.id, &out), Some(ADMIN_TOKEN))
        .await
        .expect_err("no steps");
    assert!(format!("{err:#}").contains("no steps yet"), "{err:#}");
    // An --out folder that holds something.
    let full = dir.path().join("full");
    std::fs::create_dir_all(&full).expect("a folder");
    std::fs::write(full.join("notes.txt"), "mine").expect("a file");
    let err = export_dataset(&export_args(&app, &run, &full), Some(ADMIN_TOKEN))
        .await
        .expect_err("not empty");
    assert!(format!("{err:#}").contains("--out"), "{err:#}");
    assert_eq!(
        std::fs::read_to_string(full.join("notes.txt"))
            .ok()
            .as_deref(),
        Some("mine")
    );

    // An import whose observations do not fit the run names the column; nothing is stored.
    let good = dir.path().join("good");
    export_dataset(&export_args(&app, &run, &good), Some(ADMIN_TOKEN))
        .await
        .expect("the export");
    let wider = create_run(&app, continuous_spec(DIM + 1, 10_000, 1)).await;
    let import = |run: &str, dir: &Path| ImportDatasetArgs {
        run: run.to_string(),
        kind: ImportKind::Offline,
        name: Some("from-lerobot".into()),
        dir: dir.to_path_buf(),
        server: server(&app),
    };
    let err = import_dataset(&import(&wider.id, &good), Some(ADMIN_TOKEN))
        .await
        .expect_err("3 values, not 4");
    let message = format!("{err:#}");
    assert!(
        message.contains("observation.state: 3 values a frame"),
        "{message}"
    );
    let mut rewards = pb::rewards_client::RewardsClient::new(app.channel.clone());
    let listed = rewards
        .list_datasets(pb::ListDatasetsRequest {
            run_id: wider.id.clone(),
        })
        .await
        .expect("the list")
        .into_inner();
    assert!(listed.datasets.is_empty(), "{listed:?}");
    // A folder that is no dataset.
    let plain = dir.path().join("plain");
    std::fs::create_dir_all(&plain).expect("a folder");
    let err = import_dataset(&import(&run, &plain), Some(ADMIN_TOKEN))
        .await
        .expect_err("no data/");
    assert!(
        format!("{err:#}").contains("not a LeRobotDataset folder"),
        "{err:#}"
    );
}

#[tokio::test]
async fn a_bad_row_past_the_first_chunks_stores_nothing() {
    use apprentice::domain::{Action, RunSpec};
    use apprentice::export::lerobot::{ExportStep, Layout, LeRobotWriter};

    let dir = tempfile::tempdir().expect("tempdir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(DIM, 10_000, 1)).await;
    // 6,000 frames of one episode, written as an export writes them; frame 5,000's action is
    // outside the run's bounds, so the import has streamed several chunks when it meets it.
    let spec = RunSpec::try_from(continuous_spec(DIM, 10_000, 1)).expect("a spec");
    let mut writer = LeRobotWriter::new(Layout::for_run(&spec, None));
    let mut files = writer.begin_episode(6000).expect("begin");
    for k in 0..6000 {
        let action = if k == 5000 {
            vec![5.0, 0.5]
        } else {
            vec![0.1, 0.5]
        };
        writer
            .push(&ExportStep {
                observation: vec![k as f32 * 1e-3; DIM as usize],
                action: Action::Continuous(action.clone()),
                executed_action: Action::Continuous(action),
                labeled: true,
                reward: 0.0,
                done: k == 5999,
                beta: 1.0,
                policy_version: 1,
                iteration: 1,
            })
            .expect("a step");
    }
    files.extend(writer.end_episode().expect("end"));
    files.extend(writer.finish().expect("finish"));
    let root = dir.path().join("recorded");
    for file in files {
        let path = root.join(&file.path);
        std::fs::create_dir_all(path.parent().expect("a parent")).expect("folders");
        std::fs::write(path, file.bytes).expect("a file");
    }
    let err = import_dataset(
        &ImportDatasetArgs {
            run: run.id.clone(),
            kind: ImportKind::Expert,
            name: None,
            dir: root,
            server: server(&app),
        },
        Some(ADMIN_TOKEN),
    )
    .await
    .expect_err("an action out of bounds");
    let message = format!("{err:#}");
    assert!(message.contains("row 5000: action"), "{message}");
    let mut rewards = pb::rewards_client::RewardsClient::new(app.channel.clone());
    let listed = rewards
        .list_datasets(pb::ListDatasetsRequest {
            run_id: run.id.clone(),
        })
        .await
        .expect("the list")
        .into_inner();
    assert!(listed.datasets.is_empty(), "{listed:?}");
}
