//! The `imitate` binary: the command line of the `imitate_cli` library on this process's
//! arguments.

fn main() -> std::process::ExitCode {
    // Before anything can set up iceoryx2's own handlers: SIGINT and SIGTERM recorded for
    // good, every other signal left to its default (Ctrl-Z, SIGQUIT's core dump).
    imitate_protocol::signals::install();
    std::process::ExitCode::from(imitate_cli::cli(std::env::args_os()))
}
