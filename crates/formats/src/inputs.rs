//! What a user names as a split's data (files, folders, globs) resolved into WOMD shards or
//! Argoverse 2 scenario folders.

use std::path::PathBuf;

use crate::FormatError;
use crate::av2::{is_scenario_dir, scenario_dirs};

fn input_error(input: impl std::fmt::Display, message: impl Into<String>) -> FormatError {
    FormatError::Input { input: input.to_string(), message: message.into() }
}

fn is_glob(input: &str) -> bool {
    input.contains(['*', '?', '['])
}

fn glob_matches(pattern: &str) -> Result<Vec<PathBuf>, FormatError> {
    let matches: Vec<PathBuf> = glob::glob(pattern)
        .map_err(|e| input_error(pattern, format!("bad glob pattern: {e}")))?
        .filter_map(Result::ok)
        .collect();
    if matches.is_empty() {
        return Err(input_error(pattern, "no file matches"));
    }
    Ok(matches)
}

fn is_shard_name(path: &std::path::Path) -> bool {
    path.is_file() && path.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.contains(".tfrecord"))
}

/// Expands each input: a glob pattern to the files it matches, a folder to the TFRecord shards
/// in it, a file to itself. The result is sorted and without duplicates.
pub fn expand(inputs: &[String]) -> Result<Vec<PathBuf>, FormatError> {
    let mut files = Vec::new();
    for input in inputs {
        let path = PathBuf::from(input);
        if is_glob(input) {
            let matches: Vec<PathBuf> = glob_matches(input)?.into_iter().filter(|p| p.is_file()).collect();
            if matches.is_empty() {
                return Err(input_error(input, "no file matches"));
            }
            files.extend(matches);
        } else if path.is_dir() {
            let mut shards: Vec<PathBuf> = std::fs::read_dir(&path)
                .map_err(|e| FormatError::io(&path, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| is_shard_name(p))
                .collect();
            if shards.is_empty() {
                return Err(input_error(input, "no TFRecord shards (*.tfrecord*) in this folder"));
            }
            shards.sort();
            files.extend(shards);
        } else if path.is_file() {
            files.push(path);
        } else {
            return Err(input_error(input, "no such file or folder"));
        }
    }
    files.sort();
    files.dedup();
    Ok(files)
}

/// Where a split's scenarios are: WOMD shards, or Argoverse 2 scenario folders.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Source {
    Shard(PathBuf),
    Av2Scenario(PathBuf),
}

/// Expands each input into sources: a glob to its matches; a folder of TFRecord shards to its
/// shards; an AV2 scenario folder to itself; a folder of AV2 scenario folders (a split folder
/// such as `train/`) to every folder in it; a file to itself. Sorted and without duplicates.
pub fn sources(inputs: &[String]) -> Result<Vec<Source>, FormatError> {
    let mut paths = Vec::new();
    for input in inputs {
        if is_glob(input) {
            paths.extend(glob_matches(input)?);
        } else {
            paths.push(PathBuf::from(input));
        }
    }
    let mut out = Vec::new();
    for path in paths {
        if path.is_file() {
            out.push((path.clone(), Source::Shard(path)));
        } else if path.is_dir() && is_scenario_dir(&path) {
            out.push((path.clone(), Source::Av2Scenario(path)));
        } else if path.is_dir() {
            let has_shards = std::fs::read_dir(&path)
                .map_err(|e| FormatError::io(&path, e))?
                .filter_map(|e| e.ok())
                .any(|e| is_shard_name(&e.path()));
            if has_shards {
                out.extend(expand(&[path.display().to_string()])?.into_iter().map(|p| (p.clone(), Source::Shard(p))));
            } else {
                let dirs = scenario_dirs(&path)?;
                if dirs.is_empty() {
                    return Err(input_error(
                        path.display(),
                        "neither TFRecord shards (*.tfrecord*) nor Argoverse 2 scenario folders",
                    ));
                }
                out.extend(dirs.into_iter().map(|d| (d.clone(), Source::Av2Scenario(d))));
            }
        } else {
            return Err(input_error(path.display(), "no such file or folder"));
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out.dedup_by(|a, b| a.0 == b.0);
    Ok(out.into_iter().map(|(_, s)| s).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folders_globs_and_files_resolve_to_sorted_sources_and_missing_ones_are_named() {
        let dir = tempfile::tempdir().unwrap();
        for name in ["b.tfrecord-00001", "a.tfrecord-00000", "notes.txt"] {
            std::fs::write(dir.path().join(name), b"").unwrap();
        }
        let folder = dir.path().display().to_string();
        let shards = expand(std::slice::from_ref(&folder)).unwrap();
        let names: Vec<_> = shards.iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect();
        assert_eq!(names, ["a.tfrecord-00000", "b.tfrecord-00001"]);
        let glob = format!("{folder}/*.tfrecord-*");
        assert_eq!(expand(&[glob.clone(), folder.clone()]).unwrap(), shards, "duplicates removed");
        assert_eq!(sources(&[glob]).unwrap(), shards.iter().cloned().map(Source::Shard).collect::<Vec<_>>());
        let missing = format!("{folder}/nowhere");
        let error = expand(std::slice::from_ref(&missing)).unwrap_err().to_string();
        assert!(error.contains("nowhere") && error.contains("no such file or folder"), "{error}");
        let error = sources(&[format!("{folder}/*.arrow")]).unwrap_err().to_string();
        assert!(error.contains("no file matches"), "{error}");
    }
}
