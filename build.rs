//! Compiles the wire contract in `proto/apprentice/v1/` with protox, a pure-Rust protobuf
//! compiler, so a fresh machine needs no `protoc`. The descriptor set is also written out for
//! gRPC reflection.
//!
//! `proto/onnx/onnx.proto` (ONNX's own file, unchanged) is compiled apart, into plain prost
//! messages with no services and outside the reflection set: it is the file format
//! `export::onnx` writes, not part of our wire contract.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos: Vec<PathBuf> = std::fs::read_dir("proto/apprentice/v1")?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|path| path.extension().is_some_and(|ext| ext == "proto"))
        .collect();
    // The folder too: a proto file added to it (a new service) must rebuild the code.
    println!("cargo:rerun-if-changed=proto/apprentice/v1");
    for proto in &protos {
        println!("cargo:rerun-if-changed={}", proto.display());
    }
    let descriptors = protox::compile(&protos, ["proto"])?;
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    let descriptor_path = out_dir.join("apprentice_descriptor.bin");
    std::fs::write(
        &descriptor_path,
        prost::Message::encode_to_vec(&descriptors),
    )?;
    // Every service and client decodes with the wire layer's codec: prost's, but a message
    // that does not decode is INVALID_ARGUMENT rather than INTERNAL.
    tonic_prost_build::configure()
        .codec_path("crate::proto::codec::WireCodec")
        .file_descriptor_set_path(&descriptor_path)
        .skip_protoc_run()
        .compile_fds(descriptors)?;

    let onnx = "proto/onnx/onnx.proto";
    println!("cargo:rerun-if-changed={onnx}");
    prost_build::Config::new()
        .skip_protoc_run()
        .compile_fds(protox::compile([onnx], ["proto/onnx"])?)?;
    Ok(())
}
