//! The whole `imitate` command line, with the double integrator registered first: `run`,
//! `eval`, `render`, `envs` and every role subcommand see it. The roles a run starts are
//! this binary too (the launcher re-executes the program it is), so they register it as
//! well.

fn main() -> std::process::ExitCode {
    imitate_protocol::signals::install();
    if let Err(e) = imitate_double_integrator::register() {
        eprintln!("error: {e}");
        return std::process::ExitCode::FAILURE;
    }
    std::process::ExitCode::from(imitate_cli::cli(std::env::args_os()))
}
