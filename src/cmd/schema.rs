//! `vigil schema`: prints the contract for third parties and for the cross-language tests.

use clap::{Args as ClapArgs, ValueEnum};

use crate::Failure;

/// What to print.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Format {
    /// Layouts (names, type names, sizes, alignments, field offsets) as JSON.
    Json,
    /// The byte-by-byte Markdown reference.
    Markdown,
    /// The Python ctypes mirror.
    Python,
}

#[derive(ClapArgs, Debug)]
pub struct Args {
    /// Output format.
    #[arg(long, value_enum, default_value = "markdown")]
    pub format: Format,
}

pub fn run(args: &Args) -> Result<(), Failure> {
    let text = match args.format {
        Format::Json => ipc_schemas::mirror::layout_json(),
        Format::Markdown => ipc_schemas::mirror::markdown(),
        Format::Python => ipc_schemas::mirror::python(),
    };
    print!("{text}");
    if !text.ends_with('\n') {
        println!();
    }
    Ok(())
}
