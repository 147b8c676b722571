//! The `command` matcher: a local program called with file paths.
//!
//! For each call the three input images are written as PNGs into a fresh
//! temporary folder, the placeholders of `argv` are replaced by their paths,
//! and the program runs directly (no shell, so paths with spaces or quotes
//! need no escaping) with a timeout. It must exit 0 and leave a mask PNG at
//! `{output_mask}` of the target's size. Its stdout and stderr go to files in
//! the same folder; the end of stderr is quoted when it fails.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::codec::{binary_mask, decode_image, expect_size, gray_png, rgb_png};
use super::config::{CommandMatcherConfig, Transport};
use super::error::{ServiceError, excerpt};
use super::limiter::Limiter;
use super::matcher::{MatchRequest, Matcher};

/// How often a running program is checked for exit.
const POLL: Duration = Duration::from_millis(5);

/// A configured `command` matcher.
#[derive(Debug, Clone)]
pub struct CommandMatcher {
    service: String,
    config: CommandMatcherConfig,
    limiter: Arc<Limiter>,
}

impl CommandMatcher {
    /// A matcher for the table `config` of service `name`.
    pub fn new(name: &str, config: &CommandMatcherConfig, transport: &Transport) -> Self {
        Self {
            service: name.to_string(),
            config: config.clone(),
            limiter: Limiter::new(transport.max_concurrency),
        }
    }

    /// Shares `limiter` with other users of the same service.
    pub fn with_limiter(mut self, limiter: Arc<Limiter>) -> Self {
        self.limiter = limiter;
        self
    }

    fn program(&self) -> String {
        self.config.argv.first().cloned().unwrap_or_default()
    }

    fn fail(&self, what: String) -> ServiceError {
        ServiceError::Command {
            service: self.service.clone(),
            program: self.program(),
            what,
        }
    }

    fn io(&self, what: &'static str, path: &Path, source: std::io::Error) -> ServiceError {
        ServiceError::Io {
            service: self.service.clone(),
            what,
            path: path.to_path_buf(),
            source,
        }
    }

    /// `argv` with each placeholder replaced by its path in `dir`.
    pub fn argv(&self, dir: &Path) -> Vec<String> {
        let path = |name: &str| dir.join(format!("{name}.png")).display().to_string();
        self.config
            .argv
            .iter()
            .map(|arg| {
                let mut arg = arg.clone();
                for name in super::config::COMMAND_PLACEHOLDERS {
                    arg = arg.replace(&format!("{{{name}}}"), &path(name));
                }
                arg
            })
            .collect()
    }

    fn run(&self, dir: &Path) -> Result<(), ServiceError> {
        let argv = self.argv(dir);
        let stdout_path = dir.join("stdout.txt");
        let stderr_path = dir.join("stderr.txt");
        let stdout =
            std::fs::File::create(&stdout_path).map_err(|e| self.io("create", &stdout_path, e))?;
        let stderr =
            std::fs::File::create(&stderr_path).map_err(|e| self.io("create", &stderr_path, e))?;
        let mut child = Command::new(&argv[0])
            .args(&argv[1..])
            .current_dir(dir)
            .stdin(Stdio::null())
            .stdout(stdout)
            .stderr(stderr)
            .spawn()
            .map_err(|e| self.fail(format!("cannot start: {e}")))?;
        let timeout = super::retry::seconds(self.config.timeout_s);
        let started = Instant::now();
        let status = loop {
            match child.try_wait() {
                Ok(Some(status)) => break status,
                Ok(None) if started.elapsed() >= timeout => {
                    // The child is ours; kill it rather than leave it running.
                    let _ = child.kill();
                    let _ = child.wait();
                    return Err(self.fail(format!(
                        "did not finish within {} s and was killed",
                        self.config.timeout_s
                    )));
                }
                Ok(None) => std::thread::sleep(POLL),
                Err(e) => return Err(self.fail(format!("cannot be waited for: {e}"))),
            }
        };
        if !status.success() {
            let tail = std::fs::read(&stderr_path).unwrap_or_default();
            let start = tail.len().saturating_sub(2000);
            return Err(self.fail(format!(
                "exited with {status}: {}",
                excerpt(&tail[start..], &[])
            )));
        }
        Ok(())
    }
}

impl Matcher for CommandMatcher {
    fn segment(&self, request: &MatchRequest) -> Result<image::GrayImage, ServiceError> {
        request.check(&self.service)?;
        let _permit = self.limiter.acquire();
        let dir = tempfile::Builder::new()
            .prefix("texpro-matcher-")
            .tempdir()
            .map_err(|e| self.io("create a folder in", &std::env::temp_dir(), e))?;
        let files: [(&str, Vec<u8>); 3] = [
            ("reference_image", rgb_png(&request.reference_image)),
            ("reference_mask", gray_png(&request.reference_mask)),
            ("target_image", rgb_png(&request.target_image)),
        ];
        for (name, png) in files {
            let path = dir.path().join(format!("{name}.png"));
            std::fs::write(&path, png).map_err(|e| self.io("write", &path, e))?;
        }
        self.run(dir.path())?;
        let output: PathBuf = dir.path().join("output_mask.png");
        let bytes = match std::fs::read(&output) {
            Ok(bytes) => bytes,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(self.fail("exited 0 but wrote no mask at `{output_mask}`".into()));
            }
            Err(e) => return Err(self.io("read", &output, e)),
        };
        let image = decode_image(&self.service, "the output mask", &bytes)?;
        let (width, height) = request.target_image.dimensions();
        expect_size(&self.service, "the output mask", &image, width, height)?;
        Ok(binary_mask(&image))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::services::config::{BackendConfig, ServiceConfig};
    use image::{GrayImage, Luma, Rgb, RgbImage};

    fn matcher(argv: &str, extra: &str) -> CommandMatcher {
        let text = format!("protocol = \"command\"\nargv = {argv}\n{extra}");
        let config =
            ServiceConfig::from_table("matcher", &toml::from_str(&text).unwrap(), Path::new("."))
                .unwrap();
        let BackendConfig::Command(c) = &config.backend else {
            unreachable!()
        };
        CommandMatcher::new("matcher", c, &config.transport)
    }

    fn request(target_width: u32) -> MatchRequest {
        MatchRequest {
            reference_image: RgbImage::from_pixel(12, 8, Rgb([255, 255, 255])),
            reference_mask: GrayImage::from_fn(12, 8, |x, y| Luma([if x > y { 255 } else { 0 }])),
            target_image: RgbImage::new(target_width, 8),
        }
    }

    /// `sh -c SCRIPT` with the placeholders as `$1`, `$2`, `$3`.
    fn script(script: &str) -> String {
        format!(
            r#"["sh", "-c", "{script}", "sh", "{{reference_mask}}", "{{output_mask}}", "{{target_image}}"]"#
        )
    }

    #[test]
    fn runs_the_program_with_paths_and_reads_its_mask() {
        // A matcher that answers the example mask itself.
        let m = matcher(&script("cp \\\"$1\\\" \\\"$2\\\""), "");
        let mask = m.segment(&request(12)).unwrap();
        assert_eq!(mask, request(12).reference_mask);
        let argv = m.argv(Path::new("/tmp/x y"));
        assert_eq!(
            argv[4..],
            [
                "/tmp/x y/reference_mask.png",
                "/tmp/x y/output_mask.png",
                "/tmp/x y/target_image.png"
            ]
        );
    }

    #[test]
    fn failures_are_named_with_the_end_of_stderr() {
        let m = matcher(&script("echo 'CUDA error: out of memory' >&2; exit 3"), "");
        let err = m.segment(&request(12)).unwrap_err();
        assert_eq!(
            err.to_string(),
            "service `matcher`: program `sh` exited with exit status: 3: CUDA error: out of memory"
        );
        let m = matcher(&script("true"), "");
        let err = m.segment(&request(12)).unwrap_err();
        assert!(err.to_string().contains("wrote no mask"), "{err}");
        let m = matcher(&script("echo garbage > \\\"$2\\\""), "");
        let err = m.segment(&request(12)).unwrap_err();
        assert!(err.to_string().contains("does not decode"), "{err}");
        let m = matcher(
            r#"["/nonexistent/matcher", "{target_image}", "{output_mask}"]"#,
            "",
        );
        let err = m.segment(&request(12)).unwrap_err();
        assert!(err.to_string().contains("cannot start"), "{err}");
    }

    #[test]
    fn wrong_sizes_and_timeouts() {
        let m = matcher(&script("cp \\\"$1\\\" \\\"$2\\\""), "");
        let err = m.segment(&request(10)).unwrap_err();
        assert_eq!(
            err.to_string(),
            "service `matcher`: the output mask is 12x8, expected 10x8"
        );

        let m = matcher(&script("sleep 5"), "timeout_s = 0.2");
        let started = Instant::now();
        let err = m.segment(&request(12)).unwrap_err();
        assert!(
            err.to_string().contains("did not finish within 0.2 s"),
            "{err}"
        );
        // Far below the program's 5 s: it was killed, not waited for.
        assert!(started.elapsed() < Duration::from_secs(4));
    }
}
