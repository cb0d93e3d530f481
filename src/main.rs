//! The command line: parse, dispatch, exit code. The flags are in `cli::args`, each command in
//! a module of `cli`, and what they print in the library's `report`.
#![allow(clippy::result_large_err)] // as in the library: rich errors on the cold path

mod cli;

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let args = cli::args::Cli::parse();
    match cli::run(args) {
        Ok(code) => ExitCode::from(code),
        Err(f) => {
            cli::warn(&f.message);
            ExitCode::from(f.code)
        }
    }
}
