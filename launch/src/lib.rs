//! Starting and supervising a run's roles: the run directory, the role processes'
//! bodies, the one [`supervisor`] and the hosts it runs (the launcher's roles, a joined
//! host's roles, a sweep's runs), and every role on threads of one process
//! ([`in_process`]). The `imitate` binary (`deploy`) is its command line; the Python
//! package runs that command line in its own process.

/// `println!` for what a user reads: a closed stdout (`imitate run ... | head -3`) must
/// not stop or crash a run, so a failed write is dropped (log.csv and `logs/` keep it all).
#[macro_export]
macro_rules! say {
    () => {
        $crate::say!("")
    };
    ($($t:tt)*) => {{
        use std::io::{IsTerminal as _, Write as _};
        let mut out = std::io::stdout();
        // On a terminal another process's progress bar may be on this line (the
        // learner's, under its launcher's lines): clear it first; the bar redraws itself.
        if out.is_terminal() {
            let _ = write!(out, "\r\x1b[2K");
        }
        let _ = writeln!(out, $($t)*);
    }};
}

pub mod in_process;
#[cfg(feature = "hosts")]
pub mod joined_host;
pub mod launcher;
pub mod python_host;
mod role_host;
pub mod roles;
pub mod rundir;
pub mod supervisor;
pub mod sweep;

use std::path::PathBuf;

use clap::Args;

/// Whether this build runs across hosts (cargo feature `hosts`: the zenoh bridge,
/// `imitate run --listen`, `imitate join`).
pub const HAS_HOSTS: bool = cfg!(feature = "hosts");

/// Why `--listen`, `join` and `bridge` fail in a build without the `hosts` feature.
pub const NO_HOSTS: &str = "this build of imitate runs on one host: runs across hosts \
     (`run --listen`, `join`) need the cargo feature `hosts` (cargo build --release \
     --features hosts; the Python package has it)";

/// What `run` and `prepare` take: a config and its command-line overrides.
#[derive(Args)]
pub struct RunArgs {
    /// Experiment config (TOML); see configs/ for documented examples.
    pub config: PathBuf,
    /// Number of actor processes (overrides run.actors).
    #[arg(long)]
    pub actors: Option<usize>,
    /// Run name (overrides run.name); the run directory is <out>/<name>, with a numeric
    /// suffix if that exists already.
    #[arg(long)]
    pub name: Option<String>,
    /// Folder that holds run directories.
    #[arg(long, default_value = "runs")]
    pub out: PathBuf,
    /// Master seed (overrides run.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Train round 0 on a saved dataset (a run directory or its dataset/ folder) instead
    /// of collecting expert demonstrations (overrides algorithm.dataset).
    #[arg(long, value_name = "DIR")]
    pub dataset: Option<PathBuf>,
    /// Start training from this checkpoint's weights and normaliser (same env and
    /// architecture) instead of a random init (overrides train.init_from).
    #[arg(long, value_name = "CKPT")]
    pub init_from: Option<PathBuf>,
    /// PPO's joint loss: the demonstrations (a run directory or its dataset/ folder) the
    /// BC term is computed on (overrides algorithm.bc_dataset).
    #[arg(long, value_name = "DIR")]
    pub bc_dataset: Option<PathBuf>,
    /// Label with this trained policy instead of the env's oracle (a policy.safetensors
    /// of the same env; sets expert.kind = "policy" and expert.checkpoint).
    #[arg(long, value_name = "CKPT")]
    pub expert: Option<PathBuf>,
    /// Set any config field by its dotted path, e.g. --set train.lr=3e-4 --set
    /// policy.hidden=[256,256] (the value is TOML; a bare word is a string). Checked as
    /// the file is; the flags above win over it.
    #[arg(long = "set", value_name = "FIELD=VALUE", value_parser = parse_assignment)]
    pub set: Vec<(String, toml::Value)>,
}

fn parse_assignment(arg: &str) -> Result<(String, toml::Value), String> {
    imitate_config::parse_assignment(arg)
}

/// `run` and `resume`: a bridge for other hosts (`imitate join`).
#[derive(Args)]
pub struct BridgeArgs {
    /// Listen for other hosts on this zenoh endpoint (tcp/HOST:PORT, such as
    /// tcp/0.0.0.0:7447, or tcp/127.0.0.1:7447 for hosts on this machine; tls/HOST:PORT
    /// with the --tls-* files): `imitate join ENDPOINT` there adds actors (and labellers)
    /// to this run. Needs --secret-file. (A build with the cargo feature `hosts`.)
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Option<String>,
    /// The shared secret hosts must present to join: a file only its owner can read,
    /// whose first line is at least 32 characters (`imitate secret FILE` makes one);
    /// give the same file to `imitate join`. Zenoh's user/password authentication: it
    /// refuses a host without it, but does not encrypt the data (TLS does).
    #[arg(long, value_name = "FILE")]
    pub secret_file: Option<PathBuf>,
    #[command(flatten)]
    pub tls: TlsArgs,
}

/// TLS between hosts, with mutual authentication (`imitate certs` makes the files).
#[derive(Args, Debug, Clone, Default)]
pub struct TlsArgs {
    /// The run's certificate authority (`ca.pem` of `imitate certs`), the same on every
    /// host: the other side's certificate must be signed by it.
    #[arg(long, value_name = "FILE")]
    pub tls_ca: Option<PathBuf>,
    /// This host's certificate (`HOST.pem`); host A's must name the HOST of the
    /// tls/HOST:PORT that joining hosts connect to.
    #[arg(long, value_name = "FILE")]
    pub tls_cert: Option<PathBuf>,
    /// This host's private key (`HOST.key`, owner-only).
    #[arg(long, value_name = "FILE")]
    pub tls_key: Option<PathBuf>,
}

impl TlsArgs {
    pub fn given(&self) -> bool {
        self.tls_ca.is_some() || self.tls_cert.is_some() || self.tls_key.is_some()
    }

    /// The files, checked (all three or none), with absolute paths.
    #[cfg(feature = "hosts")]
    pub fn tls(&self) -> anyhow::Result<Option<imitate_bridge::Tls>> {
        Ok(imitate_bridge::Tls::from_args(
            self.tls_ca.as_deref(),
            self.tls_cert.as_deref(),
            self.tls_key.as_deref(),
        )?)
    }

    /// The flags that give these files to another process.
    pub fn to_args(&self) -> Vec<String> {
        let mut a = Vec::new();
        for (flag, f) in [
            ("--tls-ca", &self.tls_ca),
            ("--tls-cert", &self.tls_cert),
            ("--tls-key", &self.tls_key),
        ] {
            if let Some(f) = f {
                a.extend([flag.to_owned(), f.display().to_string()]);
            }
        }
        a
    }
}
