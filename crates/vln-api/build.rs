//! Compiles `proto/vln/v1/navigator.proto` with protox (no protoc needed) and generates the
//! prost messages and tonic client/server stubs, plus the encoded file descriptor set that
//! server reflection serves. `vln.v1.Observation` is the hand-written `src/observation.rs`.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR")?);
    let proto_root = manifest.join("../../proto");
    let proto = proto_root.join("vln/v1/navigator.proto");
    println!("cargo:rerun-if-changed={}", proto.display());

    let fds = protox::compile([&proto], [&proto_root])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    let descriptor_path = out.join("vln_v1_descriptor.bin");
    std::fs::write(&descriptor_path, prost::Message::encode_to_vec(&fds))?;

    // `Observation` is written by hand (src/observation.rs): its packed features go as one
    // block copy.
    tonic_prost_build::configure()
        .extern_path(".vln.v1.Observation", "crate::observation::Observation")
        .build_client(true)
        .build_server(true)
        .compile_fds(fds)?;
    Ok(())
}
