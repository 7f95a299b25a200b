//! The layout of a demo folder, and making a folder ready for a run: created, or cleared of an
//! earlier demo's outputs (recognised by [`MARKER`]); any other non-empty folder is refused.

use std::path::{Path, PathBuf};

use crate::error::FolderError;

/// Marker file of a demo folder: a folder holding it may be cleared by the next demo run.
pub const MARKER: &str = "demo.json";

/// The entries a demo run writes into its folder (and removes from an earlier demo's folder).
pub const OUTPUTS: [&str; 6] = [
    "data",
    "runs",
    "figure.png",
    "report.md",
    "report.json",
    MARKER,
];

/// Layout of a demo folder.
#[derive(Debug, Clone)]
pub struct DemoFolder {
    /// The folder (`runs/demo` by default).
    pub root: PathBuf,
}

impl DemoFolder {
    /// The dataset folder of `domain`.
    pub fn data(&self, domain: &str) -> PathBuf {
        self.root.join("data").join(domain)
    }
    /// The source training run.
    pub fn source_run(&self) -> PathBuf {
        self.root.join("runs").join("source")
    }
    /// The adaptation run of `domain` with `method`.
    pub fn adapt_run(&self, domain: &str, method: &str) -> PathBuf {
        self.root.join("runs").join(format!("{domain}-{method}"))
    }
    /// `demo.json` ([`MARKER`]).
    pub fn marker(&self) -> PathBuf {
        self.root.join(MARKER)
    }
    /// `report.json`.
    pub fn report_json(&self) -> PathBuf {
        self.root.join("report.json")
    }
    /// `report.md`.
    pub fn report_md(&self) -> PathBuf {
        self.root.join("report.md")
    }
    /// `figure.png`.
    pub fn figure(&self) -> PathBuf {
        self.root.join("figure.png")
    }
}

/// Make `root` ready for a fresh run: create it, or clear the outputs of an earlier demo
/// (recognised by [`MARKER`]); refuse a non-empty folder that is not a demo folder.
pub fn prepare_folder(root: &Path) -> Result<DemoFolder, FolderError> {
    if root.exists() {
        if !root.is_dir() {
            return Err(FolderError::NotAFolder);
        }
        let mut entries = std::fs::read_dir(root).map_err(FolderError::List)?;
        let empty = entries.next().is_none();
        if !empty {
            if !root.join(MARKER).is_file() {
                return Err(FolderError::NotADemoFolder);
            }
            for entry in OUTPUTS {
                let p = root.join(entry);
                let removed = if p.is_dir() {
                    std::fs::remove_dir_all(&p)
                } else if p.exists() {
                    std::fs::remove_file(&p)
                } else {
                    Ok(())
                };
                removed.map_err(|source| FolderError::Clear { entry, source })?;
            }
        }
    }
    std::fs::create_dir_all(root).map_err(FolderError::Create)?;
    Ok(DemoFolder {
        root: root.to_path_buf(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_earlier_demo_is_cleared_and_a_foreign_folder_refused()
    -> Result<(), Box<dyn std::error::Error>> {
        let tmp = tempfile::tempdir()?;
        let demo = tmp.path().join("demo");
        let folder = prepare_folder(&demo)?;
        std::fs::create_dir_all(folder.data("orchard"))?;
        std::fs::write(folder.marker(), "{}")?;
        std::fs::write(folder.report_md(), "old")?;
        std::fs::write(demo.join("notes.txt"), "keep me")?;
        prepare_folder(&demo)?;
        let mut left: Vec<_> = std::fs::read_dir(&demo)?
            .map(|e| e.map(|e| e.file_name()))
            .collect::<Result<_, _>>()?;
        left.sort();
        assert_eq!(left, ["notes.txt"], "only the demo's outputs are removed");

        let err = prepare_folder(&demo)
            .err()
            .ok_or("a folder without demo.json")?;
        assert!(matches!(err, FolderError::NotADemoFolder), "{err}");
        assert!(err.to_string().contains("not a demo folder"));
        let file = tmp.path().join("file");
        std::fs::write(&file, "x")?;
        let err = prepare_folder(&file).err().ok_or("a file")?;
        assert!(matches!(err, FolderError::NotAFolder), "{err}");
        Ok(())
    }
}
