//! How one process of a run starts another: the `imitate` executable itself (`imitate
//! learner --run DIR`, ...), or, when the system runs inside a Python interpreter (the
//! `imitate` Python package), that interpreter with the package's command-line entry.

use std::ffi::OsString;
use std::path::PathBuf;
use std::process::Command;
use std::sync::OnceLock;

static HOST: OnceLock<SelfExe> = OnceLock::new();

/// The program (and its leading arguments) that runs an `imitate` subcommand.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SelfExe {
    pub program: PathBuf,
    /// Arguments before the subcommand (`-m imitate` for the Python package).
    pub prefix: Vec<OsString>,
}

impl SelfExe {
    /// What this process starts its roles with: the program set by [`SelfExe::host`], or
    /// this executable.
    pub fn current() -> std::io::Result<SelfExe> {
        if let Some(h) = HOST.get() {
            return Ok(h.clone());
        }
        Ok(SelfExe {
            program: std::env::current_exe()?,
            prefix: Vec::new(),
        })
    }

    /// Makes `exe` what [`SelfExe::current`] returns from now on in this process (a
    /// library host such as the Python interpreter, whose own executable does not take
    /// imitate's subcommands). The first call wins; later ones return false.
    pub fn host(exe: SelfExe) -> bool {
        HOST.set(exe).is_ok()
    }

    /// A command that runs an `imitate` subcommand: add the subcommand and its arguments.
    pub fn command(&self) -> Command {
        let mut cmd = Command::new(&self.program);
        cmd.args(&self.prefix);
        cmd
    }
}

impl std::fmt::Display for SelfExe {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.program.display())?;
        for a in &self.prefix {
            write!(f, " {}", a.to_string_lossy())?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hosted_exe_prefixes_its_arguments() {
        let exe = SelfExe {
            program: "/venv/bin/python".into(),
            prefix: vec!["-m".into(), "imitate".into()],
        };
        let mut cmd = exe.command();
        cmd.arg("learner");
        let args: Vec<_> = cmd.get_args().collect();
        assert_eq!(args, ["-m", "imitate", "learner"]);
        assert_eq!(cmd.get_program(), "/venv/bin/python");
        assert_eq!(exe.to_string(), "/venv/bin/python -m imitate");
        // Without a host, this test binary itself.
        assert_eq!(
            SelfExe::current().unwrap().program,
            std::env::current_exe().unwrap()
        );
    }
}
