//! Compiles vigil's log schemas (no protoc): the contract's frames.proto rendered by
//! ipc-schemas, vigil's own log.proto, and Foxglove's RawImage and Log. Writes the descriptor
//! set every MCAP channel carries as its schema, and the prost types the reader decodes with.

use std::path::PathBuf;

use prost::Message;

const FILES: [&str; 3] = [
    "vigil/v1/log.proto",
    "foxglove/RawImage.proto",
    "foxglove/Log.proto",
];
const INCLUDES: [&str; 2] = ["ipc-schemas/proto", "proto"];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto");
    println!("cargo:rerun-if-changed=ipc-schemas/proto");
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    // Without source info: this set is stored in every log, and comments would triple it.
    let schema = protox::Compiler::new(INCLUDES)?
        .include_imports(true)
        .include_source_info(false)
        .open_files(FILES)?
        .file_descriptor_set();
    std::fs::write(out.join("vigil_log.fds"), schema.encode_to_vec())?;
    let documented = protox::compile(FILES, INCLUDES)?;
    prost_build::Config::new().compile_fds(documented)?;
    Ok(())
}
