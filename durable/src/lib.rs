//! Files a crash cannot tear.
//!
//! Every durable file of a run (checkpoints, `policy.safetensors`, dataset shards and
//! their manifest, the learning curve, a resumed `log.csv`, the renewed namespace) is
//! written by [`write_atomically`], so a reader sees the old file or the whole new one.
//!
//! This crate knows nothing of runs, policies or the wire.

use std::io::Write;
use std::path::{Path, PathBuf};

/// Writes `bytes` to `path` so that readers see the old file or the whole new one: a
/// temporary file ([`temporary_path`]), fsynced, renamed, and the folder fsynced so the
/// rename itself survives a crash. A write or rename that fails removes the temporary.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = temporary_path(path);
    let staged = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = staged {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    if let Some(dir) = path.parent()
        && let Ok(d) = std::fs::File::open(dir)
    {
        // Not every filesystem allows fsync on a folder; the rename is done either way.
        let _ = d.sync_all();
    }
    Ok(())
}

/// Where [`write_atomically`] stages `path`: its extension replaced by `tmp`. A crash
/// between the write and the rename leaves only this file, which a reader of `path`
/// never opens.
pub fn temporary_path(path: &Path) -> PathBuf {
    path.with_extension("tmp")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rewrite_replaces_the_whole_file_and_leaves_no_temporary() {
        let dir = std::env::temp_dir().join(format!("imitate-durable-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("file.json");
        write_atomically(&path, b"first, longer content").unwrap();
        write_atomically(&path, b"second").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"second");
        assert!(!temporary_path(&path).exists());
        // A missing folder is an error, not a silent success.
        assert!(write_atomically(&dir.join("no/such/file"), b"x").is_err());
        // A rename that fails (onto a folder) leaves no temporary behind.
        let folder = dir.join("taken.json");
        std::fs::create_dir_all(folder.join("inside")).unwrap();
        assert!(write_atomically(&folder, b"x").is_err());
        assert!(!temporary_path(&folder).exists(), "the temporary stayed");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
