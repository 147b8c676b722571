//! Dataset runs as Slurm job arrays over a shared cache (`texpro-flow slurm`).
//!
//! A run over thousands of meshes is split into `N` shards by a hash of each
//! item's id (`run --shard I/N`); task `I` of a Slurm job array runs shard `I`.
//! The tasks share nothing but the cache folder, which must be on a filesystem
//! every node mounts at the same path: per-key locks there make a stage that
//! several shards need (a per-run stage, or per-item stages whose keys coincide)
//! run once while the others wait and then read its entry, and every shard
//! appends to its own ledger, so `status` shows progress across all of them.
//!
//! This module writes two `sbatch` scripts under `<cache>/slurm/`: the array,
//! and a report job that runs after it (`--dependency=afterany`, so it also runs
//! when some tasks failed) and writes the workflow's progress to a file. With
//! `--submit` it submits both and returns their job ids.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

use crate::workflow::Workflow;

/// The subcommand the final, dependent job runs: the workflow's HTML report
/// (its stdout, the page's path, goes to a file named after it).
pub const REPORT_SUBCOMMAND: &str = "report";

/// The folder under the cache that holds the scripts, logs and reports.
pub const SLURM_DIR: &str = "slurm";

/// An array job to write (and maybe submit) for one workflow.
#[derive(Debug, Clone, Default)]
pub struct ArrayRequest {
    /// The workflow file, absolute.
    pub workflow: PathBuf,
    /// `--set` overrides, passed on to every task unchanged.
    pub set: Vec<String>,
    /// `--service` overrides, passed on to every task unchanged.
    pub services: Vec<String>,
    /// Number of array tasks (= shards).
    pub tasks: usize,
    pub partition: Option<String>,
    /// Slurm time limit, e.g. `4:00:00`.
    pub time: Option<String>,
    /// CPUs per task; each task runs that many worker threads.
    pub cpus: Option<usize>,
    /// Memory per node, e.g. `8G`.
    pub mem: Option<String>,
    /// The texpro-flow binary the tasks run, absolute.
    pub binary: PathBuf,
    /// The working folder of the tasks (where `slurm` was called).
    pub workdir: PathBuf,
}

/// The scripts written for a request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Scripts {
    pub array: PathBuf,
    pub report: PathBuf,
    /// Where the tasks' stdout and stderr go.
    pub logs: PathBuf,
    /// The folder of the report files (`<workflow>-status-<array job id>.txt`).
    pub dir: PathBuf,
    pub workflow: String,
}

/// The job ids of a submitted array and its report job.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Submitted {
    pub array_job: String,
    pub report_job: String,
    /// The file the report job writes.
    pub report: PathBuf,
}

/// Why scripts could not be written or submitted.
#[derive(Debug, thiserror::Error)]
pub enum SlurmError {
    #[error("{0}")]
    Usage(String),
    #[error(
        "`{command}` not found on PATH: submit from a Slurm login node, or leave out `--submit` and run `sbatch` on the written script there"
    )]
    NotFound { command: String },
    #[error("`{command}` failed ({status}){}", stderr_text(.stderr))]
    Failed {
        command: String,
        status: String,
        stderr: String,
    },
    #[error("`{command}` printed no job id (stdout: `{stdout}`)")]
    NoJobId { command: String, stdout: String },
    #[error("array job {array_job} was submitted, but its report job was not: {source}")]
    ReportNotSubmitted {
        array_job: String,
        #[source]
        source: Box<SlurmError>,
    },
    #[error("cannot run `{command}`: {source}")]
    Spawn {
        command: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{0}")]
    Store(#[from] crate::cache::StoreError),
}

fn stderr_text(stderr: &str) -> String {
    let stderr = stderr.trim();
    if stderr.is_empty() {
        String::new()
    } else {
        format!(": {stderr}")
    }
}

/// Quotes a word for a POSIX shell: left alone when it is plainly safe, else
/// in single quotes (inside which only `'` itself needs care).
pub fn shell_quote(word: &str) -> String {
    let plain = !word.is_empty()
        && word
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"-_./=:,+@%".contains(&b));
    if plain {
        word.to_string()
    } else {
        format!("'{}'", word.replace('\'', r"'\''"))
    }
}

/// A command line as a user would type it, for messages.
fn command_line(program: &str, args: &[String]) -> String {
    std::iter::once(program.to_string())
        .chain(args.iter().map(|a| shell_quote(a)))
        .collect::<Vec<_>>()
        .join(" ")
}

/// A value for an `#SBATCH` line: `sbatch` splits those lines at whitespace
/// itself (honouring double quotes) and expands `%` patterns in file names.
fn directive_value(option: &str, value: &str) -> Result<String, SlurmError> {
    if value.is_empty() || value.chars().any(|c| c.is_control() || c == '"') {
        return Err(SlurmError::Usage(format!(
            "`{option}` value `{}` must be non-empty and hold no quotes or control characters (it goes on an #SBATCH line)",
            value.escape_debug()
        )));
    }
    if value.chars().any(char::is_whitespace) {
        Ok(format!("\"{value}\""))
    } else {
        Ok(value.to_string())
    }
}

/// A path for an `#SBATCH` line, plus a `%` pattern for file names; a `%` in
/// the path itself would be read as a pattern too.
fn directive_path(option: &str, path: &Path, pattern: &str) -> Result<String, SlurmError> {
    let text = path.to_str().ok_or_else(|| {
        SlurmError::Usage(format!(
            "`{option}`: path `{}` is not UTF-8",
            path.display()
        ))
    })?;
    if text.contains('%') {
        return Err(SlurmError::Usage(format!(
            "`{option}`: path `{text}` contains `%`, which sbatch reads as a file-name pattern"
        )));
    }
    let full = if pattern.is_empty() {
        text.to_string()
    } else {
        format!("{}/{pattern}", text.trim_end_matches('/'))
    };
    directive_value(option, &full)
}

fn simple_value(option: &str, value: &str) -> Result<String, SlurmError> {
    if value.chars().any(char::is_whitespace) {
        return Err(SlurmError::Usage(format!(
            "`{option}` value `{}` must hold no whitespace",
            value.escape_debug()
        )));
    }
    directive_value(option, value)
}

/// The `texpro-flow` arguments every task and the report job share: the
/// workflow and its overrides, quoted for the shell.
fn workflow_words(request: &ArrayRequest) -> Result<Vec<String>, SlurmError> {
    let workflow = request.workflow.to_str().ok_or_else(|| {
        SlurmError::Usage(format!(
            "workflow path `{}` is not UTF-8",
            request.workflow.display()
        ))
    })?;
    let mut words = vec![shell_quote(workflow)];
    for set in &request.set {
        words.push("--set".into());
        words.push(shell_quote(set));
    }
    for service in &request.services {
        words.push("--service".into());
        words.push(shell_quote(service));
    }
    Ok(words)
}

fn binary_word(request: &ArrayRequest) -> Result<String, SlurmError> {
    request.binary.to_str().map(shell_quote).ok_or_else(|| {
        SlurmError::Usage(format!(
            "binary path `{}` is not UTF-8",
            request.binary.display()
        ))
    })
}

/// The `#SBATCH` lines both jobs share: partition, time limit, folder.
fn common_directives(request: &ArrayRequest, out: &mut String) -> Result<(), SlurmError> {
    if let Some(partition) = &request.partition {
        let _ = writeln!(
            out,
            "#SBATCH --partition={}",
            simple_value("--partition", partition)?
        );
    }
    if let Some(time) = &request.time {
        let _ = writeln!(out, "#SBATCH --time={}", simple_value("--time", time)?);
    }
    let _ = writeln!(
        out,
        "#SBATCH --chdir={}",
        directive_path("--chdir", &request.workdir, "")?
    );
    Ok(())
}

/// The array script: task `I` runs `texpro-flow run WF --shard I/N`.
pub fn array_script(
    request: &ArrayRequest,
    workflow: &str,
    logs: &Path,
) -> Result<String, SlurmError> {
    let n = request.tasks;
    if n == 0 {
        return Err(SlurmError::Usage(
            "`--array 0`: expected at least one task".into(),
        ));
    }
    let mut out = String::new();
    let _ = writeln!(out, "#!/bin/bash");
    let _ = writeln!(
        out,
        "# Written by `texpro-flow slurm` for workflow `{workflow}`: task I of {n} runs shard I/{n}."
    );
    let _ = writeln!(out, "#SBATCH --job-name=texpro-{workflow}");
    let _ = writeln!(out, "#SBATCH --array=0-{}", n - 1);
    let _ = writeln!(
        out,
        "#SBATCH --output={}",
        directive_path("--output", logs, "%x-%A_%a.out")?
    );
    common_directives(request, &mut out)?;
    if let Some(cpus) = request.cpus {
        if cpus == 0 {
            return Err(SlurmError::Usage(
                "`--cpus 0`: expected at least one CPU per task".into(),
            ));
        }
        let _ = writeln!(out, "#SBATCH --cpus-per-task={cpus}");
    }
    if let Some(mem) = &request.mem {
        let _ = writeln!(out, "#SBATCH --mem={}", simple_value("--mem", mem)?);
    }
    let _ = writeln!(out, "set -euo pipefail");
    let _ = writeln!(
        out,
        "task=\"${{SLURM_ARRAY_TASK_ID:?this script is a Slurm job array: submit it with sbatch}}\""
    );
    let _ = writeln!(
        out,
        "exec {} run {} --shard \"$task/{n}\" --jobs \"${{SLURM_CPUS_PER_TASK:-1}}\" -q",
        binary_word(request)?,
        workflow_words(request)?.join(" ")
    );
    Ok(out)
}

/// The report script: the workflow's progress into `<dir>/<workflow>-<subcommand>-<id>.txt`,
/// where `<id>` is the script's first argument (the array job id).
pub fn report_script(
    request: &ArrayRequest,
    workflow: &str,
    logs: &Path,
    dir: &Path,
) -> Result<String, SlurmError> {
    let dir_text = dir
        .to_str()
        .ok_or_else(|| SlurmError::Usage(format!("cache path `{}` is not UTF-8", dir.display())))?;
    let mut out = String::new();
    let _ = writeln!(out, "#!/bin/bash");
    let _ = writeln!(
        out,
        "# Written by `texpro-flow slurm` for workflow `{workflow}`: runs after the array job (its id is $1)."
    );
    let _ = writeln!(out, "#SBATCH --job-name=texpro-{workflow}-report");
    let _ = writeln!(
        out,
        "#SBATCH --output={}",
        directive_path("--output", logs, "%x-%j.out")?
    );
    common_directives(request, &mut out)?;
    let _ = writeln!(out, "#SBATCH --cpus-per-task=1");
    let _ = writeln!(out, "set -euo pipefail");
    let _ = writeln!(
        out,
        "report={}/{}-{REPORT_SUBCOMMAND}-\"${{1:-${{SLURM_JOB_ID:-manual}}}}\".txt",
        shell_quote(dir_text),
        workflow
    );
    let _ = writeln!(
        out,
        "{} {REPORT_SUBCOMMAND} {} > \"$report.tmp\"",
        binary_word(request)?,
        workflow_words(request)?.join(" ")
    );
    // Renamed only when complete, so a reader never sees half a report.
    let _ = writeln!(out, "mv \"$report.tmp\" \"$report\"");
    let _ = writeln!(out, "echo \"report: $report\"");
    Ok(out)
}

/// The file the report job writes for an array job.
pub fn report_path(scripts: &Scripts, array_job: &str) -> PathBuf {
    scripts.dir.join(format!(
        "{}-{REPORT_SUBCOMMAND}-{array_job}.txt",
        scripts.workflow
    ))
}

/// Writes both scripts under `<cache>/slurm/`, named by a hash of their text,
/// so the same request always names the same files.
pub fn write_scripts(request: &ArrayRequest, workflow: &Workflow) -> Result<Scripts, SlurmError> {
    let dir = workflow.cache_dir.join(SLURM_DIR);
    let logs = dir.join("logs");
    std::fs::create_dir_all(&logs).map_err(|source| crate::cache::StoreError {
        action: "cannot create",
        path: logs.clone(),
        source,
    })?;
    let name = &workflow.name;
    let array = array_script(request, name, &logs)?;
    let report = report_script(request, name, &logs, &dir)?;
    let write = |kind: &str, text: &str| -> Result<PathBuf, SlurmError> {
        let hash = crate::util::sha256_hex(text.as_bytes());
        let path = dir.join(format!("{name}-{kind}-{}.sbatch", &hash[..12]));
        crate::cache::write_atomic(&path, text.as_bytes())?;
        set_executable(&path);
        Ok(path)
    };
    Ok(Scripts {
        array: write("array", &array)?,
        report: write("report", &report)?,
        logs,
        dir,
        workflow: name.clone(),
    })
}

fn set_executable(path: &Path) {
    use std::os::unix::fs::PermissionsExt;
    if let Ok(meta) = std::fs::metadata(path) {
        let mut perms = meta.permissions();
        perms.set_mode(perms.mode() | 0o111);
        let _ = std::fs::set_permissions(path, perms);
    }
}

/// The job id `sbatch --parsable` printed: `ID` or `ID;CLUSTER`.
pub fn parse_job_id(stdout: &str) -> Option<String> {
    let line = stdout.lines().map(str::trim).rfind(|l| !l.is_empty())?;
    let id = line.split(';').next()?.trim();
    (!id.is_empty() && id.bytes().all(|b| b.is_ascii_digit())).then(|| id.to_string())
}

/// Runs `sbatch --parsable ARGS` and returns the job id.
fn sbatch(args: &[String]) -> Result<String, SlurmError> {
    let mut full = vec!["--parsable".to_string()];
    full.extend_from_slice(args);
    let shown = command_line("sbatch", &full);
    let output = match Command::new("sbatch").args(&full).output() {
        Ok(output) => output,
        Err(err) if err.kind() == std::io::ErrorKind::NotFound => {
            return Err(SlurmError::NotFound {
                command: "sbatch".into(),
            });
        }
        Err(source) => {
            return Err(SlurmError::Spawn {
                command: shown,
                source,
            });
        }
    };
    let stdout = String::from_utf8_lossy(&output.stdout).into_owned();
    if !output.status.success() {
        return Err(SlurmError::Failed {
            command: shown,
            status: output.status.to_string(),
            stderr: String::from_utf8_lossy(&output.stderr).into_owned(),
        });
    }
    parse_job_id(&stdout).ok_or(SlurmError::NoJobId {
        command: shown,
        stdout: stdout.trim().to_string(),
    })
}

/// Submits the array, then the report job to run after it, whatever its tasks'
/// exit codes (`afterany`).
pub fn submit(scripts: &Scripts) -> Result<Submitted, SlurmError> {
    let text = |path: &Path| path.to_string_lossy().into_owned();
    let array_job = sbatch(&[text(&scripts.array)])?;
    let report_job = sbatch(&[
        format!("--dependency=afterany:{array_job}"),
        text(&scripts.report),
        array_job.clone(),
    ])
    .map_err(|err| SlurmError::ReportNotSubmitted {
        array_job: array_job.clone(),
        source: Box::new(err),
    })?;
    Ok(Submitted {
        report: report_path(scripts, &array_job),
        array_job,
        report_job,
    })
}

/// `texpro-flow slurm`: writes the scripts, submits them when asked, prints
/// what it did; returns the exit code (2 for bad options, 1 for Slurm errors).
pub fn cli(workflow: &Workflow, mut request: ArrayRequest, submit_now: bool, json: bool) -> i32 {
    let fail = |err: SlurmError| {
        eprintln!("error: {err}");
        match err {
            SlurmError::Usage(_) => crate::cli::EXIT_INVALID,
            _ => 1,
        }
    };
    let located = std::env::current_exe().and_then(|binary| {
        let workdir = std::env::current_dir()?;
        Ok((binary, workdir))
    });
    match located {
        Ok((binary, workdir)) => {
            request.binary = binary;
            request.workdir = workdir;
        }
        Err(err) => {
            eprintln!("error: cannot locate this texpro-flow binary or the current folder: {err}");
            return 1;
        }
    }
    let scripts = match write_scripts(&request, workflow) {
        Ok(scripts) => scripts,
        Err(err) => return fail(err),
    };
    let submitted = if submit_now {
        match submit(&scripts) {
            Ok(submitted) => Some(submitted),
            Err(err) => return fail(err),
        }
    } else {
        None
    };
    if json {
        let value = serde_json::json!({
            "array_script": scripts.array,
            "report_script": scripts.report,
            "logs": scripts.logs,
            "tasks": request.tasks,
            "array_job": submitted.as_ref().map(|s| &s.array_job),
            "report_job": submitted.as_ref().map(|s| &s.report_job),
            "report": submitted.as_ref().map(|s| &s.report),
        });
        out!("{value}");
        return 0;
    }
    out!("{}", scripts.array.display());
    out!(
        "  array of {} tasks (task I runs shard I/{}); logs in {}",
        request.tasks,
        request.tasks,
        scripts.logs.display()
    );
    out!(
        "{}\n  `{REPORT_SUBCOMMAND}` after the array",
        scripts.report.display()
    );
    match submitted {
        Some(s) => {
            out!("submitted array job {}", s.array_job);
            out!(
                "submitted report job {} (after {}): {}",
                s.report_job,
                s.array_job,
                s.report.display()
            );
        }
        None => out!(
            "submit with --submit, or:\n  id=$(sbatch --parsable {}) && id=${{id%%;*}} && sbatch --dependency=afterany:$id {} $id",
            shell_quote(&scripts.array.to_string_lossy()),
            shell_quote(&scripts.report.to_string_lossy())
        ),
    }
    0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request() -> ArrayRequest {
        ArrayRequest {
            workflow: "/data/flows/wf.toml".into(),
            set: vec!["stage.a.params.tag=it's \"x\" $HOME `id`; rm -rf /".into()],
            services: vec!["agent=mock".into()],
            tasks: 4,
            partition: Some("gpu".into()),
            time: Some("1:00:00".into()),
            cpus: Some(3),
            mem: Some("8G".into()),
            binary: "/opt/texpro flow/bin/texpro-flow".into(),
            workdir: "/data/my runs".into(),
        }
    }

    /// The shell is the oracle: what `sh` makes of the quoted word must be the
    /// word itself, for words full of what shells treat specially.
    #[test]
    fn quoting_survives_the_shell() {
        let mut rng = crate::util::Rng::new(7);
        let alphabet: Vec<char> = "ab '\"$`\\;&|<>(){}[]*?!#~=%\t\n-é".chars().collect();
        let mut words: Vec<String> = vec![String::new(), "'".into(), "''".into(), "a'b".into()];
        for _ in 0..60 {
            let len = rng.below(12) as usize;
            words.push(
                (0..len)
                    .map(|_| alphabet[rng.below(alphabet.len() as u64) as usize])
                    .collect(),
            );
        }
        let script: String = words
            .iter()
            .map(|w| format!("printf '%s\\0' {}\n", shell_quote(w)))
            .collect();
        let output = Command::new("sh").arg("-c").arg(&script).output().unwrap();
        assert!(output.status.success(), "{output:?}");
        let printed: Vec<String> = String::from_utf8(output.stdout)
            .unwrap()
            .split('\0')
            .map(str::to_string)
            .collect();
        // One empty piece after the last NUL.
        assert_eq!(&printed[..printed.len() - 1], &words[..]);
    }

    #[test]
    fn plain_words_stay_unquoted() {
        assert_eq!(shell_quote("/a/b-c_d.toml"), "/a/b-c_d.toml");
        assert_eq!(shell_quote("stage.x.params.k=3"), "stage.x.params.k=3");
        assert_eq!(shell_quote("a b"), "'a b'");
        assert_eq!(shell_quote(""), "''");
    }

    #[test]
    fn the_array_script_runs_one_shard_per_task() {
        let script = array_script(&request(), "wf", Path::new("/c/slurm/logs")).unwrap();
        for line in [
            "#SBATCH --job-name=texpro-wf",
            "#SBATCH --array=0-3",
            "#SBATCH --output=/c/slurm/logs/%x-%A_%a.out",
            "#SBATCH --partition=gpu",
            "#SBATCH --time=1:00:00",
            "#SBATCH --chdir=\"/data/my runs\"",
            "#SBATCH --cpus-per-task=3",
            "#SBATCH --mem=8G",
        ] {
            assert!(
                script.lines().any(|l| l == line),
                "no `{line}` in:\n{script}"
            );
        }
        let exec = script.lines().find(|l| l.starts_with("exec ")).unwrap();
        assert_eq!(
            exec,
            "exec '/opt/texpro flow/bin/texpro-flow' run /data/flows/wf.toml --set \
             'stage.a.params.tag=it'\\''s \"x\" $HOME `id`; rm -rf /' --service agent=mock \
             --shard \"$task/4\" --jobs \"${SLURM_CPUS_PER_TASK:-1}\" -q"
        );
    }

    #[test]
    fn the_report_script_names_its_file_after_the_array_job() {
        let script = report_script(
            &request(),
            "wf",
            Path::new("/c/slurm/logs"),
            Path::new("/c/slurm"),
        )
        .unwrap();
        assert!(script.contains("#SBATCH --output=/c/slurm/logs/%x-%j.out\n"));
        assert!(script.contains("#SBATCH --partition=gpu\n"));
        assert!(
            !script.contains("--mem"),
            "the report needs no memory request"
        );
        assert!(script.contains(&format!(
            "report=/c/slurm/wf-{REPORT_SUBCOMMAND}-\"${{1:-${{SLURM_JOB_ID:-manual}}}}\".txt\n"
        )));
        assert!(script.contains(&format!(
            "'/opt/texpro flow/bin/texpro-flow' {REPORT_SUBCOMMAND} /data/flows/wf.toml --set"
        )));
    }

    #[test]
    fn bad_directive_values_are_refused_by_name() {
        let mut bad = request();
        bad.partition = Some("a b".into());
        let err = array_script(&bad, "wf", Path::new("/l")).unwrap_err();
        assert_eq!(
            err.to_string(),
            "`--partition` value `a b` must hold no whitespace"
        );
        let mut bad = request();
        bad.mem = Some("8G\n#SBATCH --x".into());
        let err = array_script(&bad, "wf", Path::new("/l")).unwrap_err();
        assert!(err.to_string().starts_with("`--mem` value"), "{err}");
        let mut bad = request();
        bad.workdir = "/data/100%".into();
        let err = array_script(&bad, "wf", Path::new("/l")).unwrap_err();
        assert!(err.to_string().contains("contains `%`"), "{err}");
        let mut bad = request();
        bad.tasks = 0;
        assert!(array_script(&bad, "wf", Path::new("/l")).is_err());
    }

    #[test]
    fn job_ids_are_parsed_with_or_without_a_cluster() {
        assert_eq!(parse_job_id("1234\n").as_deref(), Some("1234"));
        assert_eq!(parse_job_id("77;cluster-a\n").as_deref(), Some("77"));
        assert_eq!(
            parse_job_id("sbatch: warning: x\n88\n").as_deref(),
            Some("88")
        );
        assert_eq!(parse_job_id(""), None);
        assert_eq!(parse_job_id("Submitted batch job 5\n"), None);
    }
}
