//! Files and folders that appear under their names only whole: written under a hidden
//! `.partial-` name beside the final one, synced and renamed when complete, and removed when
//! given up (an error, a stop request, a dropped writer). A process killed mid-write leaves
//! only the hidden name, which readers of folders skip and the next write replaces.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::FormatError;

/// The prefix of names being written.
pub const PARTIAL_PREFIX: &str = ".partial-";

/// The hidden name `path` is written under until it is whole.
pub fn partial_path(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!("{PARTIAL_PREFIX}{name}"))
}

/// True for a name that is being written (or was left by a killed writer).
pub fn is_partial(path: &Path) -> bool {
    path.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with(PARTIAL_PREFIX))
}

/// A file being written; nothing is at its path until [`PartialFile::commit`].
pub struct PartialFile {
    file: Option<File>,
    partial: PathBuf,
    path: PathBuf,
}

impl PartialFile {
    pub fn create(path: &Path) -> Result<Self, FormatError> {
        let partial = partial_path(path);
        let file = File::create(&partial).map_err(|e| FormatError::io(&partial, e))?;
        Ok(PartialFile { file: Some(file), partial, path: path.to_owned() })
    }

    /// The final path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Syncs the file and renames it to its final path.
    pub fn commit(mut self) -> Result<(), FormatError> {
        let file = self.file.take().expect("a partial file is committed once");
        let done = file
            .sync_all()
            .map_err(|e| FormatError::io(&self.partial, e))
            .and_then(|()| std::fs::rename(&self.partial, &self.path).map_err(|e| FormatError::io(&self.path, e)));
        if done.is_err() {
            let _ = std::fs::remove_file(&self.partial);
        }
        done
    }

    fn file(&mut self) -> std::io::Result<&mut File> {
        self.file.as_mut().ok_or_else(|| std::io::Error::other("written after commit"))
    }
}

impl Write for PartialFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.file()?.write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.file()?.flush()
    }
}

impl Drop for PartialFile {
    fn drop(&mut self) {
        if self.file.take().is_some() {
            let _ = std::fs::remove_file(&self.partial);
        }
    }
}

/// A folder being filled; nothing is at its path until [`PartialDir::commit`].
pub struct PartialDir {
    partial: Option<PathBuf>,
    path: PathBuf,
}

impl PartialDir {
    /// Starts the folder `path` afresh (a partial one left by a killed writer is replaced).
    pub fn create(path: &Path) -> Result<Self, FormatError> {
        let partial = partial_path(path);
        if partial.exists() {
            std::fs::remove_dir_all(&partial).map_err(|e| FormatError::io(&partial, e))?;
        }
        std::fs::create_dir(&partial).map_err(|e| FormatError::io(&partial, e))?;
        Ok(PartialDir { partial: Some(partial), path: path.to_owned() })
    }

    /// Where the folder's files are written until it is committed.
    pub fn dir(&self) -> &Path {
        self.partial.as_deref().expect("a partial folder is used until committed")
    }

    /// The final path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Renames the folder to its final path, replacing a folder of that name (the same scene
    /// written again). Its files must have been synced by their writers.
    pub fn commit(mut self) -> Result<(), FormatError> {
        let partial = self.partial.take().expect("a partial folder is committed once");
        let done = (|| {
            if self.path.exists() {
                std::fs::remove_dir_all(&self.path).map_err(|e| FormatError::io(&self.path, e))?;
            }
            std::fs::rename(&partial, &self.path).map_err(|e| FormatError::io(&self.path, e))
        })();
        if done.is_err() {
            let _ = std::fs::remove_dir_all(&partial);
        }
        done
    }
}

impl Drop for PartialDir {
    fn drop(&mut self) {
        if let Some(partial) = self.partial.take() {
            let _ = std::fs::remove_dir_all(partial);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_appears_only_when_committed_and_a_dropped_one_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.bin");
        let mut file = PartialFile::create(&path).unwrap();
        file.write_all(b"abc").unwrap();
        assert!(!path.exists());
        assert!(partial_path(&path).exists());
        file.commit().unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"abc");
        assert!(!partial_path(&path).exists());

        let given_up = dir.path().join("b.bin");
        let mut file = PartialFile::create(&given_up).unwrap();
        file.write_all(b"abc").unwrap();
        drop(file);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1, "only a.bin is left");
    }

    #[test]
    fn a_folder_replaces_its_old_self_whole() {
        let root = tempfile::tempdir().unwrap();
        let path = root.path().join("scene");
        for content in [&b"old"[..], b"new"] {
            let dir = PartialDir::create(&path).unwrap();
            std::fs::write(dir.dir().join("f"), content).unwrap();
            assert!(is_partial(dir.dir()));
            dir.commit().unwrap();
        }
        assert_eq!(std::fs::read(path.join("f")).unwrap(), b"new");
        drop(PartialDir::create(&root.path().join("other")).unwrap());
        assert_eq!(std::fs::read_dir(root.path()).unwrap().count(), 1);
    }
}
