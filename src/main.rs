//! The `texpro-flow` binary: parse the command line, call the library, map
//! errors to exit codes.

use clap::Parser;

fn main() {
    let cli = texpro_flow::cli::Cli::parse();
    let code = match texpro_flow::cli::run(cli) {
        Ok(code) => code,
        Err(err) => {
            eprintln!("error: {err:#}");
            1
        }
    };
    std::process::exit(code);
}
