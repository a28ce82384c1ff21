//! Compiles the .proto files with protox (pure Rust: no system protoc needed)
//! and keeps the encoded descriptor set for gRPC server reflection.
use prost::Message as _;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=objloc");
    let fds = protox::compile(["objloc/v1/objloc.proto"], ["."])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("objloc_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure()
        .bytes(".objloc.v1.ObjectSet.payload")
        .codec_path("crate::codec::CallerCodec")
        .compile_fds(fds)?;
    Ok(())
}
