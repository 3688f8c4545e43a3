//! Hostile and malformed input over the real server: each request is refused with a status
//! that names the field, and nothing of it is stored.

use std::collections::BTreeSet;

use crate::common::*;
use apprentice::proto as pb;
use prost::Message;
use tonic::Code;

/// The paths of every enum field reachable from `apprentice.v1.RunSpec`, read from the
/// descriptor set the server serves for reflection.
fn enum_fields_of_run_spec() -> BTreeSet<String> {
    let set = prost_types::FileDescriptorSet::decode(pb::FILE_DESCRIPTOR_SET)
        .expect("the descriptor set decodes");
    let messages: Vec<(String, &prost_types::DescriptorProto)> = set
        .file
        .iter()
        .flat_map(|file| {
            let package = file.package().to_string();
            file.message_type
                .iter()
                .map(move |m| (format!(".{package}.{}", m.name()), m))
        })
        .collect();
    fn walk(
        messages: &[(String, &prost_types::DescriptorProto)],
        name: &str,
        prefix: &str,
        depth: usize,
        out: &mut BTreeSet<String>,
    ) {
        let Some((_, message)) = messages.iter().find(|(n, _)| n == name) else {
            return;
        };
        for field in &message.field {
            let path = format!("{prefix}{}", field.name());
            match field.r#type() {
                prost_types::field_descriptor_proto::Type::Enum => {
                    out.insert(path);
                }
                prost_types::field_descriptor_proto::Type::Message if depth < 6 => walk(
                    messages,
                    field.type_name(),
                    &format!("{path}."),
                    depth + 1,
                    out,
                ),
                _ => {}
            }
        }
    }
    let mut out = BTreeSet::new();
    walk(&messages, ".apprentice.v1.RunSpec", "", 0, &mut out);
    out
}

#[tokio::test]
async fn every_enum_of_a_run_spec_refuses_a_value_it_does_not_know() {
    type Set = fn(&mut pb::RunSpec, i32);
    let setters: [(&str, Set); 5] = [
        ("algorithm", |s, v| s.algorithm = v),
        ("irl.reward_update", |s, v| {
            s.irl.get_or_insert_with(Default::default).reward_update = v
        }),
        ("irl.reward_class", |s, v| {
            s.irl.get_or_insert_with(Default::default).reward_class = v
        }),
        ("labeling.expert", |s, v| {
            s.labeling.get_or_insert_with(Default::default).expert = v
        }),
        ("labeling.order", |s, v| {
            s.labeling.get_or_insert_with(Default::default).order = v
        }),
    ];
    // A new enum field in the spec must join this test.
    let covered: BTreeSet<String> = setters.iter().map(|(path, _)| path.to_string()).collect();
    assert_eq!(covered, enum_fields_of_run_spec());

    let dir = tempfile::tempdir().expect("a temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut runs = app.runs();
    for (path, set) in setters {
        for value in [99, -1] {
            let mut spec = continuous_spec(2, 10, 2);
            set(&mut spec, value);
            let status = runs
                .create_run(pb::CreateRunRequest { spec: Some(spec) })
                .await
                .expect_err("an unknown enum value is refused");
            assert_eq!(status.code(), Code::InvalidArgument, "{path}: {status:?}");
            assert!(
                status.message().starts_with(&format!("spec.{path}:")),
                "{path}: {}",
                status.message()
            );
        }
    }
    let listed = runs
        .list_runs(pb::ListRunsRequest {})
        .await
        .expect("listing works")
        .into_inner();
    assert!(listed.runs.is_empty(), "nothing was created: {listed:?}");
    app.server.shutdown().await.expect("clean shutdown");
}
