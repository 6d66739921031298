//! The `imitate` binary: the command line of the `imitate_cli` library on this process's
//! arguments.

fn main() -> std::process::ExitCode {
    std::process::ExitCode::from(imitate_cli::cli(std::env::args_os()))
}
