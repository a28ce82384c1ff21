//! Compiles the .proto files with protox (pure Rust: no system protoc needed).
fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=objloc");
    let fds = protox::compile(["objloc/v1/objloc.proto"], ["."])?;
    tonic_prost_build::configure().bytes(".objloc.v1.ObjectSet.payload").compile_fds(fds)?;
    Ok(())
}
