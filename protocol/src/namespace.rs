//! Run isolation: every run's iceoryx2 files carry the run's own prefix.

use std::path::{Path, PathBuf};

use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;

/// The iceoryx2 namespace of one run: a file prefix such as `imx_3fa2c1d09b_`.
///
/// iceoryx2 puts the prefix on every file and shared-memory object it makes, and nodes
/// under one prefix cannot see services under another, so two runs on one machine never
/// meet. After a run, [`Namespace::remove_residue`] deletes what iceoryx2 keeps by design
/// (one small management segment per prefix) and anything a killed process left.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Namespace {
    prefix: String,
}

/// Where iceoryx2 keeps its non-shm files by default.
const IOX2_ROOT: &str = "/tmp/iceoryx2";
const SHM_DIR: &str = "/dev/shm";

impl Namespace {
    /// A fresh namespace for a new run, unique on this machine.
    pub fn fresh() -> Self {
        use std::time::{SystemTime, UNIX_EPOCH};
        let nanos = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        // Mix time and pid, then keep 40 well-mixed bits: runs started in the same
        // nanosecond by different processes still differ.
        let seed = (nanos as u64) ^ ((std::process::id() as u64) << 20);
        let id = crate::seeds::splitmix(seed) & 0xff_ffff_ffff;
        Self::from_id(&format!("{id:010x}"))
    }

    /// A fresh namespace that sweeps itself when dropped: for benchmarks and tests that
    /// open services of their own.
    pub fn scratch() -> ScratchNamespace {
        ScratchNamespace(Self::fresh())
    }

    /// The namespace of run id `id` (letters and digits, at most 16).
    pub fn from_id(id: &str) -> Self {
        let clean: String = id
            .chars()
            .filter(|c| c.is_ascii_alphanumeric())
            .take(16)
            .collect();
        Self {
            prefix: format!("imx_{clean}_"),
        }
    }

    /// Parses what [`Namespace::id`] printed (as stored in a run directory).
    pub fn parse(text: &str) -> Option<Self> {
        let id = text.trim();
        (!id.is_empty() && id.len() <= 16 && id.chars().all(|c| c.is_ascii_alphanumeric()))
            .then(|| Self::from_id(id))
    }

    /// The run id inside the prefix.
    pub fn id(&self) -> &str {
        &self.prefix[4..self.prefix.len() - 1]
    }

    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The iceoryx2 config of this namespace.
    pub fn config(&self) -> Result<Config, String> {
        let mut cfg = Config::default();
        cfg.global.prefix = FileName::new(self.prefix.as_bytes())
            .map_err(|e| format!("invalid iceoryx2 prefix {}: {e:?}", self.prefix))?;
        Ok(cfg)
    }

    /// This namespace's iceoryx2 config as iceoryx2's own TOML file format: written to a
    /// run directory's `config/iceoryx2.toml`, it lets iceoryx2's tools (`iox2 service
    /// list`, `iox2 node list`, run from that directory) see the run's services and nodes.
    pub fn config_file(&self) -> Result<String, String> {
        let cfg = self.config()?;
        toml::to_string(&cfg).map_err(|e| format!("cannot write the iceoryx2 config: {e}"))
    }

    /// Paths of every file of this namespace that exists now.
    pub fn residue(&self) -> Vec<PathBuf> {
        let mut found = Vec::new();
        collect_prefixed(Path::new(SHM_DIR), &self.prefix, false, &mut found);
        collect_prefixed(Path::new(IOX2_ROOT), &self.prefix, true, &mut found);
        found
    }

    /// Number of live iceoryx2 nodes (processes) of this namespace.
    pub fn alive_nodes(&self) -> usize {
        let mut alive = 0;
        if let Ok(cfg) = self.config() {
            let _ = Node::<ipc::Service>::list(&cfg, |state| {
                if let NodeState::Alive(_) = state {
                    alive += 1;
                }
                CallbackProgression::Continue
            });
        }
        alive
    }

    /// Names of the live iceoryx2 nodes of this namespace (each role's node is named after
    /// its role).
    pub fn alive_node_names(&self) -> Vec<String> {
        let mut names = Vec::new();
        if let Ok(cfg) = self.config() {
            let _ = Node::<ipc::Service>::list(&cfg, |state| {
                if let NodeState::Alive(view) = &state
                    && let Some(d) = view.details()
                {
                    names.push(d.name().as_str().to_owned());
                }
                CallbackProgression::Continue
            });
        }
        names
    }

    /// Makes every file of this namespace that others may write owner-only (mode 0600);
    /// returns how many it changed. iceoryx2 0.10 creates its management segment
    /// (`*.global_mgmt`, 16 bytes) readable and writable by everyone, with no setting to
    /// change that; every role of a run runs as the same user, so owner-only loses nothing.
    pub fn make_owner_only(&self) -> usize {
        use std::os::unix::fs::PermissionsExt;
        self.residue()
            .iter()
            .filter(|p| {
                std::fs::metadata(p).is_ok_and(|m| {
                    m.is_file()
                        && m.permissions().mode() & 0o022 != 0
                        && std::fs::set_permissions(p, std::fs::Permissions::from_mode(0o600))
                            .is_ok()
                })
            })
            .count()
    }

    /// Refuses iceoryx2's shared folder (`/tmp/iceoryx2`, made by the first process of
    /// any user to need it) and its `nodes` and `services` if another user could change
    /// what is in them: one owned by someone else (but root), or writable by others
    /// without the sticky bit. A missing folder is iceoryx2's to make (owner-only).
    pub fn check_shared_folders() -> Result<(), String> {
        use std::os::unix::fs::{MetadataExt, PermissionsExt};
        let me = std::fs::metadata("/proc/self").map(|m| m.uid()).ok();
        let root = Path::new(IOX2_ROOT);
        for dir in [root.to_owned(), root.join("nodes"), root.join("services")] {
            if let Ok(m) = std::fs::symlink_metadata(&dir) {
                let verdict = folder_verdict(m.is_dir(), m.uid(), m.permissions().mode(), me);
                verdict.map_err(|why| {
                    format!(
                        "iceoryx2's shared folder {} {why}: another user could read or change \
                         this run's shared memory; remove it (iceoryx2 makes it again, \
                         owner-only)",
                        dir.display()
                    )
                })?;
            }
        }
        Ok(())
    }

    /// Removes every file of this namespace; call it only when no process of the run is
    /// left. Dead nodes' stale resources are released first, then files are swept by prefix.
    /// Returns how many files were removed.
    pub fn remove_residue(&self) -> usize {
        if let Ok(cfg) = self.config() {
            let _ = Node::<ipc::Service>::list(&cfg, |state| {
                if let NodeState::Dead(view) = state {
                    let _ = view.try_remove_stale_resources();
                }
                CallbackProgression::Continue
            });
        }
        let files = self.residue();
        files
            .iter()
            .filter(|p| std::fs::remove_file(p).is_ok())
            .count()
    }
}

impl Namespace {
    /// Whether no process of this namespace lives or is starting: every node it lists is
    /// dead (none alive, none half-made or unreadable).
    fn every_node_dead(&self) -> bool {
        let Ok(cfg) = self.config() else {
            return false;
        };
        let mut dead = true;
        let listed = Node::<ipc::Service>::list(&cfg, |state| {
            if !matches!(state, NodeState::Dead(_)) {
                dead = false;
            }
            CallbackProgression::Continue
        });
        listed.is_ok() && dead
    }

    /// The namespaces of runs that are gone but left files: every node dead and no file
    /// touched for `quiet` (a run that is just starting has fresh files before its first
    /// node is listed alive, so young residue is left for a later sweep).
    pub fn abandoned(quiet: std::time::Duration) -> Vec<Namespace> {
        let mut files = Vec::new();
        collect_prefixed(Path::new(SHM_DIR), "imx_", false, &mut files);
        collect_prefixed(Path::new(IOX2_ROOT), "imx_", true, &mut files);
        let mut by_id: std::collections::BTreeMap<String, bool> = Default::default();
        for f in &files {
            let name = f.file_name().map(|n| n.to_string_lossy().into_owned());
            let Some(id) = name
                .as_deref()
                .and_then(|n| n.strip_prefix("imx_")?.split('_').next())
            else {
                continue;
            };
            let young = std::fs::metadata(f)
                .and_then(|m| m.modified())
                .map_or(true, |t| t.elapsed().map_or(true, |age| age < quiet));
            *by_id.entry(id.to_owned()).or_default() |= young;
        }
        by_id
            .into_iter()
            .filter(|(_, young)| !young)
            .filter_map(|(id, _)| Namespace::parse(&id))
            .filter(|ns| ns.every_node_dead())
            .collect()
    }
}

/// A [`Namespace`] whose files are removed when it goes out of scope ([`Namespace::scratch`]).
/// Drop every port and node of it first (declare them after the guard).
#[derive(Debug)]
pub struct ScratchNamespace(Namespace);

impl std::ops::Deref for ScratchNamespace {
    type Target = Namespace;

    fn deref(&self) -> &Namespace {
        &self.0
    }
}

impl Drop for ScratchNamespace {
    fn drop(&mut self) {
        self.0.remove_residue();
    }
}

/// Whether a shared folder of owner `uid` and `mode` is safe for user `me`: a folder (not
/// a link), owned by `me` or root, not writable by others unless sticky.
fn folder_verdict(is_dir: bool, uid: u32, mode: u32, me: Option<u32>) -> Result<(), String> {
    if !is_dir {
        return Err("is not a folder (a link?)".into());
    }
    if uid != 0 && Some(uid) != me {
        return Err(format!("belongs to user {uid}, not to this user"));
    }
    if mode & 0o022 != 0 && mode & 0o1000 == 0 {
        return Err(format!(
            "is writable by other users (mode {:o}, not sticky)",
            mode & 0o7777
        ));
    }
    Ok(())
}

fn collect_prefixed(dir: &Path, prefix: &str, recurse: bool, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        let is_dir = entry.file_type().map(|t| t.is_dir()).unwrap_or(false);
        if is_dir {
            if recurse {
                collect_prefixed(&path, prefix, true, out);
            }
        } else if entry.file_name().to_string_lossy().starts_with(prefix) {
            out.push(path);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Review finding 7: iceoryx2's shared folder is refused when another user owns it or
    /// could write into it (a sticky folder like /tmp is fine), or when it is a link.
    #[test]
    fn a_shared_folder_another_user_could_change_is_refused() {
        let me = Some(1000);
        assert_eq!(folder_verdict(true, 1000, 0o40750, me), Ok(()));
        assert_eq!(folder_verdict(true, 0, 0o40755, me), Ok(()));
        assert_eq!(folder_verdict(true, 0, 0o41777, me), Ok(()));
        let e = folder_verdict(true, 1001, 0o40700, me).unwrap_err();
        assert!(e.contains("belongs to user 1001"), "{e}");
        let e = folder_verdict(true, 1000, 0o40777, me).unwrap_err();
        assert!(e.contains("mode 777"), "{e}");
        assert!(folder_verdict(false, 1000, 0o120777, me).is_err());
        // This machine's own folder passes.
        assert_eq!(Namespace::check_shared_folders(), Ok(()));
    }

    /// iceoryx2's own config loader reads the written file back as this namespace's
    /// config: its tools run from a run directory see the run's prefix.
    #[test]
    fn the_config_file_is_iceoryx2s_config_of_the_run() {
        let ns = Namespace::fresh();
        let dir = std::env::temp_dir().join(format!("imitate-iox2cfg-{}", ns.id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("iceoryx2.toml");
        std::fs::write(&path, ns.config_file().unwrap()).unwrap();
        let file = iceoryx2::prelude::FilePath::new(path.to_str().unwrap().as_bytes()).unwrap();
        let back = Config::from_file(&file).unwrap();
        assert_eq!(back, ns.config().unwrap());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Files of a namespace with no node, untouched for longer than the quiet time, are
    /// abandoned; fresh ones (a run starting) are not.
    #[test]
    fn only_quiet_residue_without_live_nodes_is_abandoned() {
        let old = Namespace::fresh();
        let young = Namespace::fresh();
        let path = |ns: &Namespace| Path::new(SHM_DIR).join(format!("{}test_residue", ns.prefix()));
        for ns in [&old, &young] {
            std::fs::write(path(ns), b"x").unwrap();
        }
        let long_ago = std::time::SystemTime::now() - std::time::Duration::from_secs(3600);
        std::fs::File::options()
            .write(true)
            .open(path(&old))
            .unwrap()
            .set_modified(long_ago)
            .unwrap();
        let found = Namespace::abandoned(std::time::Duration::from_secs(60));
        assert!(found.contains(&old), "{found:?}");
        assert!(!found.contains(&young), "{found:?}");
        assert_eq!(old.remove_residue(), 1);
        assert_eq!(young.remove_residue(), 1);
    }

    #[test]
    fn ids_round_trip_and_differ() {
        let a = Namespace::fresh();
        let b = Namespace::parse(a.id()).unwrap();
        assert_eq!(a, b);
        assert!(a.prefix().starts_with("imx_") && a.prefix().ends_with('_'));
        assert!(Namespace::parse("../etc").is_none());
        assert_ne!(Namespace::from_id("a1"), Namespace::from_id("a2"));
    }
}
