//! A small builder around a temporary project folder and the real binary.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub const BIN: &str = env!("CARGO_BIN_EXE_texpro-flow");

/// A temporary folder holding workflow files, manifests and a cache.
pub struct Project {
    pub dir: tempfile::TempDir,
}

/// The result of one CLI call.
pub struct Run {
    pub output: Output,
}

impl Run {
    pub fn code(&self) -> i32 {
        self.output.status.code().unwrap_or(-1)
    }

    pub fn stdout(&self) -> String {
        String::from_utf8_lossy(&self.output.stdout).into_owned()
    }

    pub fn stderr(&self) -> String {
        String::from_utf8_lossy(&self.output.stderr).into_owned()
    }

    /// The JSON summary `run --json` prints as its last stdout line.
    pub fn summary(&self) -> serde_json::Value {
        let stdout = self.stdout();
        let last = stdout.lines().last().unwrap_or("");
        serde_json::from_str(last).unwrap_or_else(|err| {
            panic!(
                "no JSON summary ({err}); stdout:\n{stdout}\nstderr:\n{}",
                self.stderr()
            )
        })
    }

    /// `(ran, cached, failed, skipped)` of a `run --json`.
    pub fn counts(&self) -> (u64, u64, u64, u64) {
        let s = self.summary();
        let n = |k: &str| s[k].as_u64().unwrap_or(u64::MAX);
        (n("ran"), n("cached"), n("failed"), n("skipped"))
    }

    #[track_caller]
    pub fn success(self) -> Self {
        assert_eq!(
            self.code(),
            0,
            "expected success; stdout:\n{}\nstderr:\n{}",
            self.stdout(),
            self.stderr()
        );
        self
    }
}

impl Project {
    pub fn new() -> Self {
        Self {
            dir: tempfile::tempdir().expect("temp dir"),
        }
    }

    pub fn path(&self, relative: &str) -> PathBuf {
        self.dir.path().join(relative)
    }

    pub fn file(&self, relative: &str, text: &str) -> &Self {
        let path = self.path(relative);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, text).unwrap();
        self
    }

    /// A manifest with items `i0..i{n-1}`.
    pub fn manifest(&self, relative: &str, n: usize) -> &Self {
        let lines: Vec<String> = (0..n)
            .map(|i| format!("{{\"id\": \"i{i}\", \"object\": \"thing {i}\"}}"))
            .collect();
        self.file(relative, &(lines.join("\n") + "\n"))
    }

    pub fn command(&self, args: &[&str]) -> Command {
        let mut command = Command::new(BIN);
        command.args(args).current_dir(self.dir.path());
        command.env_remove("NO_COLOR");
        command
    }

    pub fn run(&self, args: &[&str]) -> Run {
        Run {
            output: self.command(args).output().expect("the binary runs"),
        }
    }
}

/// What `materials.export` publishes in `out/<item>/`.
pub const EXPORT_FILES: [&str; 5] = [
    "model.gltf",
    "model.bin",
    "model.obj",
    "model.mtl",
    "provenance.json",
];

/// The shared Sweet Home 3D furniture, `shared/data/sweethome3d/blendswap-cc-0`
/// beside the checkout (or under `TEXPRO_TEST_DATA`).
pub fn sweethome3d() -> PathBuf {
    let relative = "sweethome3d/blendswap-cc-0";
    if let Some(dir) = std::env::var_os("TEXPRO_TEST_DATA") {
        return PathBuf::from(dir).join(relative);
    }
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .map(|a| a.join("shared/data").join(relative))
        .find(|p| p.is_dir())
        .expect("test data `shared/data/sweethome3d` not found; set TEXPRO_TEST_DATA")
}

/// Every regular file under `dir`, with its bytes, sorted by relative path.
pub fn tree(dir: &Path) -> Vec<(String, Vec<u8>)> {
    fn walk(base: &Path, dir: &Path, out: &mut Vec<(String, Vec<u8>)>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for entry in entries.flatten() {
            let path = entry.path();
            if path.is_dir() {
                walk(base, &path, out);
            } else {
                let rel = path
                    .strip_prefix(base)
                    .unwrap()
                    .to_string_lossy()
                    .into_owned();
                out.push((rel, std::fs::read(&path).unwrap()));
            }
        }
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out);
    out.sort();
    out
}
