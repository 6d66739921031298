//! The run directory: `config.toml` (resolved), `namespace`, `config/iceoryx2.toml` (the
//! namespace as iceoryx2's tools read it), `lock`, `logs/`,
//! `init.safetensors` (a copy of `--init-from`), and what the learner writes (`log.csv`,
//! `curve.png`, `curve.svg`, `policy.safetensors`, `checkpoints/`, `dataset/`).

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, bail};
use imitate_config::Config;
use imitate_protocol::{Namespace, Schema};

/// A prepared run directory, as every role reads it.
pub struct RunDir {
    pub path: PathBuf,
    pub config: Config,
    pub namespace: Namespace,
}

impl RunDir {
    /// Creates `<out>/<name>` (or `<name>-2`, `-3`, ... if taken) with the resolved config
    /// and a fresh namespace.
    pub fn create(out: &Path, config: Config) -> anyhow::Result<Self> {
        std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
        let base = config.run.name.clone();
        let mut path = out.join(&base);
        let mut n = 1;
        // create_dir (not _all) fails if it exists, so two launchers never share a directory.
        while let Err(e) = std::fs::create_dir(&path) {
            if e.kind() != std::io::ErrorKind::AlreadyExists {
                return Err(e).with_context(|| format!("cannot create {}", path.display()));
            }
            n += 1;
            path = out.join(format!("{base}-{n}"));
        }
        // Owner-only: its config, logs and data are the user's (a run across hosts has a
        // secret's file beside it, and its logs name the hosts).
        owner_only(&path)?;
        std::fs::create_dir_all(path.join("logs"))?;
        let namespace = Namespace::fresh();
        imitate_durable::write_atomically(&path.join("config.toml"), config.to_toml().as_bytes())
            .with_context(|| format!("cannot write {}/config.toml", path.display()))?;
        let id = format!("{}\n", namespace.id());
        imitate_durable::write_atomically(&path.join("namespace"), id.as_bytes())
            .with_context(|| format!("cannot write {}/namespace", path.display()))?;
        let run = Self {
            path,
            config,
            namespace,
        };
        run.write_iceoryx2_config()?;
        Ok(run)
    }

    /// Writes `config/iceoryx2.toml`: iceoryx2's config with this run's prefix, so
    /// iceoryx2's tools started in the run directory (`iox2 service list`, `iox2 node
    /// list`) see its services and nodes.
    pub fn write_iceoryx2_config(&self) -> anyhow::Result<()> {
        let dir = self.path.join("config");
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
        let text = self.namespace.config_file().map_err(anyhow::Error::msg)?;
        let path = dir.join("iceoryx2.toml");
        imitate_durable::write_atomically(&path, text.as_bytes())
            .with_context(|| format!("cannot write {}", path.display()))
    }

    /// Opens a run directory prepared by `create`.
    pub fn open(path: &Path) -> anyhow::Result<Self> {
        let config_path = path.join("config.toml");
        if !config_path.exists() {
            bail!(
                "{} is not a run directory (no config.toml); `imitate run` prepares one",
                path.display()
            );
        }
        let config = Config::load(&config_path)?;
        load_env(&config)?;
        let ns_path = path.join("namespace");
        let text = std::fs::read_to_string(&ns_path)
            .with_context(|| format!("cannot read {}", ns_path.display()))?;
        let namespace = Namespace::parse(&text)
            .with_context(|| format!("{} does not hold a valid run id", ns_path.display()))?;
        Ok(Self {
            path: path.to_owned(),
            config,
            namespace,
        })
    }

    /// Rewrites `config.toml` from `self.config`.
    pub fn write_config(&self) -> anyhow::Result<()> {
        let path = self.path.join("config.toml");
        imitate_durable::write_atomically(&path, self.config.to_toml().as_bytes())
            .with_context(|| format!("cannot write {}", path.display()))
    }

    /// An exclusive lock on the directory (`lock` file, flock), held while the returned
    /// file lives: one launcher at a time drives a run.
    pub fn lock(&self) -> anyhow::Result<std::fs::File> {
        lock_folder(&self.path, "another imitate launcher (run or resume)")
    }

    /// A fresh namespace for this directory (resuming: the old one may hold residue of
    /// killed processes).
    pub fn renew_namespace(&mut self) -> anyhow::Result<()> {
        let namespace = Namespace::fresh();
        let path = self.path.join("namespace");
        imitate_durable::write_atomically(&path, format!("{}\n", namespace.id()).as_bytes())
            .with_context(|| format!("cannot write {}", path.display()))?;
        self.namespace = namespace;
        self.write_iceoryx2_config()
    }

    /// Opens (appending, creating it owner-only) the log or stderr file at `path`.
    pub fn open_log(path: &Path) -> anyhow::Result<std::fs::File> {
        use std::os::unix::fs::OpenOptionsExt;
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .mode(0o600)
            .open(path)
            .with_context(|| format!("cannot open {}", path.display()))
    }

    pub fn log_path(&self, role: &str) -> PathBuf {
        self.path.join("logs").join(format!("{role}.log"))
    }

    /// Where the launcher sends a role's stderr (appended to across resumes).
    pub fn stderr_path(&self, role: &str) -> PathBuf {
        self.path.join("logs").join(format!("{role}.stderr"))
    }
}

/// Makes directory `path` readable by its owner only.
pub fn owner_only(path: &Path) -> anyhow::Result<()> {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o700))
        .with_context(|| format!("cannot make {} owner-only", path.display()))
}

/// The schema of a config's services: env, dims and the policy's architecture.
pub fn schema(config: &Config) -> anyhow::Result<Schema> {
    let spec = imitate_envs::spec(&config.env.id)?;
    Ok(Schema {
        env_id: spec.id.to_owned(),
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
        policy: imitate_learner::policy_meta(config, &spec).architecture(),
    })
}

/// Holds `DIR/lock` exclusively (flock) while the returned file lives; refused at once
/// when `holder` (named in the error) holds it.
pub fn lock_folder(dir: &Path, holder: &str) -> anyhow::Result<std::fs::File> {
    use std::os::fd::AsRawFd;
    let path = dir.join("lock");
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    // SAFETY: flock(2) on a file descriptor this function owns; no memory involved.
    let r = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if r != 0 {
        bail!(
            "{} is in use by {holder}; wait for it to end",
            dir.display()
        );
    }
    Ok(file)
}

/// How long a dead run's files must have been left alone before a sweep removes them: a
/// run that is just starting has files before its first node is listed alive.
const ABANDONED_AFTER: Duration = Duration::from_secs(60);

/// Removes the shared-memory files of every run whose processes are all gone (killed,
/// crashed, or outlived by their files), wherever its run directory is; `run`, `resume`
/// and `clean` call it first.
pub fn sweep_abandoned() {
    for ns in Namespace::abandoned(ABANDONED_AFTER) {
        // iceoryx2 releases a dead node's resources itself first; count them all.
        let before = ns.residue().len();
        ns.remove_residue();
        let removed = before.saturating_sub(ns.residue().len());
        if removed > 0 {
            say!(
                "swept {removed} shared-memory file(s) of dead run {} (its processes are gone)",
                ns.id()
            );
        }
    }
}

/// Makes the Python env of a checkpoint (env id `gymnasium:ID` or `factory:M:F`) known to
/// this process: from the `config.toml` of the run it belongs to (beside it, or one
/// folder up for `checkpoints/`), which says where a factory's module is and with what
/// keyword arguments and success rule; a Gymnasium id without such a run is made with
/// no keyword arguments. Nothing for one of ours.
pub fn load_env_of_checkpoint(checkpoint: &Path, env_id: &str) -> anyhow::Result<()> {
    if !imitate_envs::is_foreign_id(env_id) {
        return Ok(());
    }
    let folder = checkpoint.parent().unwrap_or(Path::new("."));
    let runs = [folder.join("config.toml"), folder.join("../config.toml")];
    for path in runs.iter().filter(|p| p.exists()) {
        let config = Config::load(path)?;
        if config.env.id == env_id {
            return load_env(&config);
        }
    }
    anyhow::ensure!(
        env_id.starts_with("gymnasium:"),
        "{} is a policy of `{env_id}`, and no config.toml of its run beside it says where          that factory's module is: evaluate the run's own checkpoint (RUN/policy.safetensors)",
        checkpoint.display()
    );
    Ok(())
}

/// Makes a config's Python env (`[env] gymnasium` or `factory`) known to this process, so
/// `imitate_envs::spec` and `make` find it under `env.id`; nothing for one of ours (a URDF
/// robot's `urdf:PATH` id is read from its file by `spec` and `make` themselves, the
/// launcher's first `spec` refusing a file that cannot be used before any role starts).
/// Fails where no Python is loaded (the plain binary) or the env cannot be made.
pub fn load_env(config: &Config) -> anyhow::Result<()> {
    let env = &config.env;
    if !env.is_python() {
        return Ok(());
    }
    imitate_envs::load_foreign(&imitate_envs::ForeignSource {
        id: env.id.clone(),
        gymnasium: env.gymnasium.clone(),
        kwargs_json: serde_json::to_string(&env.kwargs)?,
        factory: env.factory.clone(),
        python_path: env.python_path.clone(),
        success_key: env.success_key.clone(),
        distance: env
            .distance_key
            .clone()
            .zip(env.success_radius)
            .map(|(key, r)| {
                let loose = env.loose_success_radius.unwrap_or(r);
                (key, r, loose)
            }),
    })?;
    Ok(())
}
