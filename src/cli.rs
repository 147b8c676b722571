//! The command line: clap subcommands that call into the library, print, and
//! choose exit codes (0 success, 1 failed items or corruption, 2 invalid
//! workflow or usage).

use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::Ordering;

use clap::{Args, Parser, Subcommand};

use crate::exec::{self, ProgressMode, RunOptions, Session};
use crate::workflow::{Overrides, Workflow};

/// texpro-flow: text-guided PBR texturing with procedural materials, as a
/// cached workflow of stages.
#[derive(Debug, Parser)]
#[command(name = "texpro-flow", version, about, max_term_width = 100)]
pub struct Cli {
    /// Print only failures and the final summary.
    #[arg(short, long, global = true)]
    pub quiet: bool,
    /// An extra folder of procedural materials (`<category>/<name>.toml`).
    #[arg(long, global = true, value_name = "DIR")]
    pub materials: Vec<PathBuf>,
    #[command(subcommand)]
    pub command: Command,
}

/// The workflow file and its overrides, shared by most subcommands.
#[derive(Debug, Args)]
pub struct WorkflowArgs {
    /// The workflow file (TOML).
    pub workflow: PathBuf,
    /// Override a value: `stage.X.params.k=v`, `dataset.sample=20`, `workflow.seed=3`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Swap a service's backend: `agent=mock`, `diffusion=synthetic`.
    #[arg(long = "service", value_name = "NAME=PROTOCOL")]
    pub service: Vec<String>,
}

/// Item selection, shared by `run` and `plan`.
#[derive(Debug, Args)]
pub struct SelectArgs {
    /// Only these items (comma-separated ids).
    #[arg(long, value_delimiter = ',', value_name = "ID,..")]
    pub items: Vec<String>,
    /// At most N items.
    #[arg(long, value_name = "N")]
    pub limit: Option<usize>,
    /// Run this stage and what it needs, nothing after it.
    #[arg(long, value_name = "STAGE")]
    pub until: Option<String>,
    /// Only shard I of N (items partitioned by a hash of their id).
    #[arg(long, value_name = "I/N", value_parser = parse_shard)]
    pub shard: Option<(usize, usize)>,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run a workflow: every item through every stage, cached.
    Run {
        #[command(flatten)]
        workflow: WorkflowArgs,
        #[command(flatten)]
        select: SelectArgs,
        /// Worker threads (default: all cores).
        #[arg(long, short = 'j', value_name = "N")]
        jobs: Option<usize>,
        /// Stop starting new stages after the first failure.
        #[arg(long)]
        fail_fast: bool,
        /// Print a JSON summary as the last line of stdout.
        #[arg(long)]
        json: bool,
    },
    /// Dry run: per item and stage, cached or to run, and why.
    Plan {
        #[command(flatten)]
        workflow: WorkflowArgs,
        #[command(flatten)]
        select: SelectArgs,
        #[arg(long)]
        json: bool,
    },
    /// Progress of a workflow across all its runs and shards.
    Status {
        #[command(flatten)]
        workflow: WorkflowArgs,
        #[arg(long)]
        json: bool,
    },
    /// A stage's key, field by field, and what changed since its cached entry.
    Explain {
        #[command(flatten)]
        workflow: WorkflowArgs,
        #[arg(long)]
        item: Option<String>,
        #[arg(long)]
        stage: String,
    },
    /// A stage's outputs as paths in the store.
    Show {
        #[command(flatten)]
        workflow: WorkflowArgs,
        #[arg(long)]
        item: Option<String>,
        #[arg(long)]
        stage: String,
        #[arg(long)]
        json: bool,
    },
    /// The stage graph in Graphviz DOT.
    Graph {
        #[command(flatten)]
        workflow: WorkflowArgs,
    },
    /// Every stage kind with its inputs, outputs, params, defaults and docs.
    Stages {
        #[arg(long)]
        json: bool,
        /// As a Markdown reference (the README's stage table).
        #[arg(long)]
        markdown: bool,
    },
    /// Re-hash the store; exit 1 on corruption, naming the bad entries.
    Verify {
        #[command(flatten)]
        workflow: WorkflowArgs,
    },
    /// One static HTML page with the images of every item (default `<out>/report/`).
    Report {
        #[command(flatten)]
        workflow: WorkflowArgs,
        /// The folder to write `index.html` and its images to.
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
    },
    /// Write (and with --submit, submit) a Slurm job array: task I runs shard I/N,
    /// and a dependent job writes the workflow's progress when they are done.
    Slurm {
        #[command(flatten)]
        workflow: WorkflowArgs,
        /// Number of array tasks (shards).
        #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..))]
        array: u32,
        #[arg(long, value_name = "P")]
        partition: Option<String>,
        /// Time limit per task, e.g. `4:00:00`.
        #[arg(long, value_name = "T")]
        time: Option<String>,
        /// CPUs per task (each task runs as many worker threads).
        #[arg(long, value_name = "C", value_parser = clap::value_parser!(u32).range(1..))]
        cpus: Option<u32>,
        /// Memory per task, e.g. `8G`.
        #[arg(long, value_name = "M")]
        mem: Option<String>,
        /// Submit with `sbatch` and print the job ids.
        #[arg(long)]
        submit: bool,
        #[arg(long)]
        json: bool,
    },
    /// The procedural material library: list, render, contact sheet, self-fit.
    Materials {
        #[command(subcommand)]
        command: MaterialsCommand,
    },
    /// Benchmarks (not tests): `bench materials`, `bench raycast`, `bench optimize`,
    /// `bench demo`, `bench previews`.
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
    /// Evaluations of the method: `eval run WF` scores a finished run,
    /// `eval recover` fits known materials back (no AI service).
    Eval {
        #[command(subcommand)]
        command: EvalCommand,
    },
    /// Remove what no entry needs; with --max-size, least recently used entries
    /// too (never what the latest run of a workflow needs).
    Gc {
        #[command(flatten)]
        workflow: WorkflowArgs,
        /// Size cap for the blobs, e.g. `20G`.
        #[arg(long, value_name = "SIZE")]
        max_size: Option<String>,
    },
}

#[derive(Debug, Subcommand)]
pub enum MaterialsCommand {
    /// Every material with its category.
    List {
        /// An array of objects with at least `name` and `category`.
        #[arg(long)]
        json: bool,
    },
    /// All maps of one material plus its exemplar render.
    Render {
        /// A library name or a graph file.
        material: String,
        #[arg(long, default_value_t = 512)]
        size: usize,
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
    },
    /// A labelled contact sheet of every library material.
    Sheet {
        #[arg(long, value_name = "PNG")]
        out: PathBuf,
        /// Side of each thumbnail in pixels.
        #[arg(long, default_value_t = 160)]
        thumb: usize,
    },
    /// Perturb a material's differentiable params, then fit them back to its
    /// exemplar by gradient descent (proves the gradients end to end).
    Fit {
        material: String,
        #[arg(long, default_value_t = 0.2)]
        perturb: f32,
        #[arg(long, default_value_t = 200)]
        iters: usize,
        #[arg(long, default_value_t = 128)]
        size: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

#[derive(Debug, Subcommand)]
pub enum EvalCommand {
    /// Score the latest run of a workflow with synthetic references against
    /// their hidden ground truth, per item and part: agent category (top-1,
    /// top-3), matched material, fit PSNR, relit PSNR in held-out views under
    /// held-out light; prints a table and writes a CSV.
    Run {
        #[command(flatten)]
        workflow: WorkflowArgs,
        /// Where to write the CSV (default `<out>/eval.csv`).
        #[arg(long, value_name = "FILE")]
        csv: Option<PathBuf>,
        /// Side of the relit images in pixels.
        #[arg(long, default_value_t = crate::eval::table::RelitOptions::default().resolution)]
        resolution: u32,
        /// Rays per pixel of the relit images.
        #[arg(long, default_value_t = crate::eval::table::RelitOptions::default().samples)]
        samples: u32,
    },
    /// Render known library materials (perturbed) on a mesh with the fit's
    /// renderer, fit them back from the library's, and report masked PSNR in
    /// the fitted views and in held-out views under held-out light.
    Recover {
        /// The mesh (OBJ or glTF); repeat for several.
        #[arg(long, required = true)]
        mesh: Vec<PathBuf>,
        /// Hidden materials: `part=material,...` (others picked by part name).
        #[arg(long, value_delimiter = ',', value_name = "PART=MATERIAL,..")]
        parts_materials: Vec<String>,
        /// Write one row per part: `mesh,part,material,...,fit_psnr,relit_psnr,...`.
        #[arg(long, value_name = "FILE")]
        csv: Option<PathBuf>,
        /// Write reference, start, fitted and relit images per mesh here.
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// Largest move of each hidden normalised parameter.
        #[arg(long, default_value_t = 0.1)]
        perturb: f32,
        /// Start from another material of the same category.
        #[arg(long)]
        start_from_other: bool,
        /// Log-intensity jitter (per channel) of the reference lights.
        #[arg(long, default_value_t = crate::eval::recover::RecoverOptions::default().light_jitter)]
        light_jitter: f32,
        /// Start the fit at the hidden UV scale times this (checks the UV-scale search).
        #[arg(long, default_value_t = 1.0)]
        start_uv_factor: f32,
        /// Light-only iterations before the fit's two stages (stage 0).
        #[arg(long, default_value_t = crate::optim::fit::FitOptions::default().light_warmup_iters)]
        light_warmup_iters: usize,
        /// Blur of stage 1's coarse pixel term at its start, in view sides (0: off).
        #[arg(long, default_value_t = crate::optim::fit::FitOptions::default().coarse_sigma)]
        coarse_sigma: f32,
        /// Any other fit setting, named as the `materials.optimize` param of
        /// the same name (`prior.weight=1e-4`, `joint_iters=80`); repeat for
        /// several.
        #[arg(long = "fit", value_name = "KEY=VALUE")]
        fit: Vec<String>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Forward and forward+backward time of the library's most expensive graph
    /// (or `--material NAME`) at 512^2 and 2048^2.
    Materials {
        #[arg(long, value_name = "NAME")]
        material: Option<String>,
    },
    /// BVH build time and primary-ray throughput (Mrays/s) over the part masks
    /// of all candidate views; `--export` writes the rays for the Open3D peer
    /// (`benches/peers/raycast_open3d.py`).
    Raycast {
        #[arg(long, value_name = "PATH")]
        mesh: PathBuf,
        #[arg(long, default_value_t = 16)]
        views: u32,
        #[arg(long, default_value_t = 512)]
        size: u32,
        #[arg(long, value_name = "DIR")]
        export: Option<PathBuf>,
    },
    /// Time of one Adam iteration of the material fit (2 views at 512^2 by
    /// default) and of a whole default fit; `--export` writes the scene for
    /// the Mitsuba peer (`benches/peers/mitsuba_iteration.py`).
    Optimize {
        #[arg(long, value_name = "PATH")]
        mesh: PathBuf,
        #[arg(long, default_value_t = 2)]
        views: usize,
        #[arg(long, default_value_t = 512)]
        size: u32,
        #[arg(long, default_value_t = 10)]
        iterations: usize,
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// Skip the whole default fit.
        #[arg(long)]
        no_full_fit: bool,
        #[arg(long, value_name = "DIR")]
        export: Option<PathBuf>,
    },
    /// A workflow (the demo by default) run by this binary and by
    /// `--baseline` in turn, each in a fresh cache, `--runs` rounds: per
    /// stage and item the median seconds of both and their ratio, the whole
    /// runs' wall times, and the PSNR of each relight preview against the
    /// baseline's.
    Demo {
        /// The binary to compare with (e.g. a build of the previous `main`).
        #[arg(long, value_name = "PATH")]
        baseline: PathBuf,
        #[arg(long, value_name = "WORKFLOW", default_value = "workflows/demo.toml")]
        workflow: PathBuf,
        #[arg(long, default_value_t = 3)]
        runs: usize,
        /// `--jobs` of every run (default: all cores).
        #[arg(short, long)]
        jobs: Option<usize>,
        /// An override passed to both binaries (`stage.X.params.k=v`).
        #[arg(long, value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Keep the runs' caches and outputs in this folder.
        #[arg(long, value_name = "DIR")]
        keep: Option<PathBuf>,
    },
    /// The PSNR of every `<item>/relight/*.png` of one out folder against
    /// the same file in another.
    Previews {
        #[arg(long, value_name = "OUT_DIR")]
        baseline: PathBuf,
        #[arg(long, value_name = "OUT_DIR")]
        candidate: PathBuf,
    },
}

fn parse_shard(text: &str) -> Result<(usize, usize), String> {
    let (i, n) = text
        .split_once('/')
        .ok_or_else(|| format!("`{text}`: expected I/N, e.g. 0/4"))?;
    let i: usize = i
        .trim()
        .parse()
        .map_err(|_| format!("`{text}`: I is not a number"))?;
    let n: usize = n
        .trim()
        .parse()
        .map_err(|_| format!("`{text}`: N is not a number"))?;
    if n == 0 || i >= n {
        return Err(format!("`{text}`: expected 0 <= I < N"));
    }
    Ok((i, n))
}

/// Exit code for an invalid workflow or usage.
pub const EXIT_INVALID: i32 = 2;

fn load(args: &WorkflowArgs) -> Result<Workflow, i32> {
    let overrides = Overrides {
        set: args.set.clone(),
        services: args.service.clone(),
    };
    Workflow::load(&args.workflow, &overrides).map_err(|errors| {
        eprintln!("{errors}");
        EXIT_INVALID
    })
}

fn options(select: &SelectArgs) -> RunOptions {
    RunOptions {
        items: select.items.clone(),
        limit: select.limit,
        until: select.until.clone(),
        shard: select.shard,
        ..Default::default()
    }
}

fn open<'w>(workflow: &'w Workflow, options: &RunOptions) -> Result<Session<'w>, i32> {
    Session::open(workflow, options).map_err(|err| {
        eprintln!("error: {err}");
        match err {
            exec::SessionError::Store(_) => 1,
            _ => EXIT_INVALID,
        }
    })
}

/// Runs the parsed command line; returns the process exit code.
pub fn run(cli: Cli) -> anyhow::Result<i32> {
    let quiet = cli.quiet;
    let code = match cli.command {
        Command::Run {
            workflow,
            select,
            jobs,
            fail_fast,
            json,
        } => cmd_run(&workflow, &select, jobs, fail_fast, json, quiet),
        Command::Plan {
            workflow,
            select,
            json,
        } => cmd_plan(&workflow, &select, json),
        Command::Status { workflow, json } => cmd_status(&workflow, json),
        Command::Explain {
            workflow,
            item,
            stage,
        } => cmd_explain(&workflow, item.as_deref(), &stage),
        Command::Show {
            workflow,
            item,
            stage,
            json,
        } => cmd_show(&workflow, item.as_deref(), &stage, json),
        Command::Graph { workflow } => match load(&workflow) {
            Ok(wf) => {
                crate::util::write_stdout(&wf.to_dot());
                0
            }
            Err(code) => code,
        },
        Command::Stages { json, markdown } => cmd_stages(json, markdown),
        Command::Verify { workflow } => cmd_verify(&workflow),
        Command::Gc { workflow, max_size } => cmd_gc(&workflow, max_size.as_deref()),
        Command::Report { workflow, out } => cmd_report(&workflow, out.as_deref()),
        Command::Slurm {
            workflow,
            array,
            partition,
            time,
            cpus,
            mem,
            submit,
            json,
        } => {
            let workflow_file = crate::util::absolute(&workflow.workflow);
            match load(&workflow) {
                Ok(wf) => crate::slurm::cli(
                    &wf,
                    crate::slurm::ArrayRequest {
                        workflow: workflow_file,
                        set: workflow.set,
                        services: workflow.service,
                        tasks: array as usize,
                        partition,
                        time,
                        cpus: cpus.map(|c| c as usize),
                        mem,
                        ..Default::default()
                    },
                    submit,
                    json,
                ),
                Err(code) => code,
            }
        }
        Command::Materials { command } => cmd_materials(&cli.materials, command),
        Command::Bench { command } => cmd_bench(&cli.materials, command),
        Command::Eval { command } => cmd_eval(&cli.materials, command),
    };
    Ok(code)
}

fn install_ctrlc() {
    let _ = ctrlc::set_handler(|| {
        let cancel = exec::cancel_flag();
        if cancel.swap(true, Ordering::SeqCst) {
            eprintln!("interrupted again: exiting now");
            std::process::exit(130);
        }
        eprintln!("interrupting: waiting for running stages to stop (Ctrl-C again to exit now)");
    });
}

fn cmd_run(
    args: &WorkflowArgs,
    select: &SelectArgs,
    jobs: Option<usize>,
    fail_fast: bool,
    json: bool,
    quiet: bool,
) -> i32 {
    let workflow = match load(args) {
        Ok(wf) => wf,
        Err(code) => return code,
    };
    install_ctrlc();
    let mut options = options(select);
    options.jobs = jobs;
    options.fail_fast = fail_fast;
    options.progress = if quiet || json {
        ProgressMode::Quiet
    } else {
        ProgressMode::Auto
    };
    let summary = match exec::run(&workflow, &options) {
        Ok(summary) => summary,
        Err(err) => {
            eprintln!("error: {err}");
            return match err {
                exec::SessionError::Store(_) => 1,
                _ => EXIT_INVALID,
            };
        }
    };
    if !summary.failures.is_empty() {
        eprintln!("\n{} failure(s):", summary.failures.len());
        let width = summary
            .failures
            .iter()
            .map(|f| f.item.len())
            .max()
            .unwrap_or(4)
            .max(4);
        let stage_width = summary
            .failures
            .iter()
            .map(|f| f.stage.len())
            .max()
            .unwrap_or(5)
            .max(5);
        eprintln!("  {:width$}  {:stage_width$}  error", "item", "stage");
        for failure in &summary.failures {
            let first = failure.error.lines().next().unwrap_or("");
            eprintln!(
                "  {:width$}  {:stage_width$}  {first}",
                failure.item, failure.stage
            );
        }
    }
    let interrupted = exec::cancel_flag().load(Ordering::Relaxed);
    if !quiet || json {
        eprintln!(
            "{} items: {} ran, {} cached, {} failed, {} skipped in {:.2} s{}",
            summary.items,
            summary.ran,
            summary.cached,
            summary.failed,
            summary.skipped,
            summary.duration_s,
            if interrupted { " (interrupted)" } else { "" }
        );
    }
    if json {
        let text = serde_json::to_string(&summary).unwrap_or_default();
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "{text}");
    }
    if interrupted {
        130
    } else if summary.failed > 0 {
        1
    } else {
        0
    }
}

fn cmd_plan(args: &WorkflowArgs, select: &SelectArgs, json: bool) -> i32 {
    let workflow = match load(args) {
        Ok(wf) => wf,
        Err(code) => return code,
    };
    let session = match open(&workflow, &options(select)) {
        Ok(s) => s,
        Err(code) => return code,
    };
    let steps = session.plan();
    let cached = steps.iter().filter(|s| s.state == "cached").count();
    let errors = steps.iter().filter(|s| s.state == "error").count();
    let to_run = steps.len() - cached - errors;
    if json {
        let value = serde_json::json!({
            "steps": steps,
            "cached": cached,
            "run": to_run,
            "errors": errors,
            "problems": session.problems.iter().map(|p| serde_json::json!({"item": p.item, "error": p.message})).collect::<Vec<_>>(),
        });
        out!("{value}");
    } else {
        let mut out = std::io::stdout().lock();
        for step in &steps {
            let reason = if step.reason.is_empty() {
                String::new()
            } else {
                format!("  ({})", step.reason)
            };
            let _ = writeln!(
                out,
                "{:7} {} / {}{reason}",
                step.state, step.item, step.stage
            );
        }
        for problem in &session.problems {
            let _ = writeln!(out, "error   {}: {}", problem.item, problem.message);
        }
        let _ = writeln!(
            out,
            "{} items, {} stage executions: {cached} cached, {to_run} to run, {errors} errors",
            session.items.len(),
            steps.len()
        );
    }
    0
}

fn cmd_status(args: &WorkflowArgs, json: bool) -> i32 {
    let workflow = match load(args) {
        Ok(wf) => wf,
        Err(code) => return code,
    };
    let status = exec::plan::status(&workflow.cache_dir, &workflow.name);
    if json {
        out!("{}", serde_json::to_string(&status).unwrap_or_default());
        return 0;
    }
    out!(
        "workflow `{}`: {} run(s) recorded",
        workflow.name,
        status.runs
    );
    out!(
        "  {:16} {:>8} {:>8} {:>8} {:>8}",
        "stage",
        "done",
        "running",
        "failed",
        "skipped"
    );
    for stage in &workflow.stages {
        let s = status.stages.get(&stage.name).cloned().unwrap_or_default();
        out!(
            "  {:16} {:>8} {:>8} {:>8} {:>8}",
            stage.name,
            s.done,
            s.running,
            s.failed,
            s.skipped
        );
    }
    if !status.usage.is_empty() {
        out!(
            "paid calls: {} ({} prompt + {} completion tokens, ${:.4})",
            status.usage.calls,
            status.usage.prompt_tokens,
            status.usage.completion_tokens,
            status.usage.cost_usd
        );
    }
    for failure in &status.failures {
        out!(
            "failed: `{}` / `{}`: {}",
            failure.item,
            failure.stage,
            failure.error.lines().next().unwrap_or("")
        );
    }
    0
}

fn step_for(
    args: &WorkflowArgs,
    item: Option<&str>,
    stage: &str,
) -> Result<(Workflow, exec::plan::Step), i32> {
    let workflow = load(args)?;
    let result = {
        let session = open(&workflow, &RunOptions::default())?;
        session.step(item.unwrap_or("-"), stage)
    };
    match result {
        Ok(step) => Ok((workflow, step)),
        Err(err) => {
            eprintln!("error: {err}");
            Err(EXIT_INVALID)
        }
    }
}

fn cmd_explain(args: &WorkflowArgs, item: Option<&str>, stage: &str) -> i32 {
    let (workflow, step) = match step_for(args, item, stage) {
        Ok(found) => found,
        Err(code) => return code,
    };
    let Some(description) = &step.description else {
        out!(
            "stage `{stage}` of item `{}`: key unknown ({}): an upstream stage must run first",
            step.item,
            step.reason
        );
        return 0;
    };
    out!("stage `{stage}` of item `{}`", step.item);
    out!("key {}", step.key.as_deref().unwrap_or("?"));
    let value = serde_json::to_value(description).unwrap_or_default();
    if let serde_json::Value::Object(fields) = &value {
        for (name, field) in fields {
            out!("  {name}: {field}");
        }
    }
    if step.state == "cached" {
        out!("cached: nothing changed since the entry was written");
    } else {
        let store = match crate::cache::Store::open(&workflow.cache_dir) {
            Ok(store) => store,
            Err(err) => {
                eprintln!("error: {err}");
                return 1;
            }
        };
        let refs = store.read_refs(&workflow.name, item.unwrap_or(".run"));
        match refs.get(stage).and_then(|key| store.read_entry(key)) {
            Some(previous) => {
                out!("changed since the cached entry {}:", previous.key.short());
                for change in exec::plan::diff_descriptions(&previous.description, description) {
                    out!("  {change}");
                }
            }
            None => out!("not cached: {}", step.reason),
        }
    }
    0
}

fn cmd_show(args: &WorkflowArgs, item: Option<&str>, stage: &str, json: bool) -> i32 {
    let (workflow, step) = match step_for(args, item, stage) {
        Ok(found) => found,
        Err(code) => return code,
    };
    let Some(entry) = &step.entry else {
        eprintln!(
            "error: stage `{stage}` of item `{}` is not cached ({}); run it first",
            step.item, step.reason
        );
        return 1;
    };
    let store = match crate::cache::Store::open(&workflow.cache_dir) {
        Ok(store) => store,
        Err(err) => {
            eprintln!("error: {err}");
            return 1;
        }
    };
    let mut outputs = serde_json::Map::new();
    for (name, artifact) in &entry.outputs {
        match store.materialize(artifact) {
            Ok(path) => {
                outputs.insert(name.clone(), path.display().to_string().into());
            }
            Err(err) => {
                eprintln!("error: output `{name}`: {err}");
                return 1;
            }
        }
    }
    if json {
        out!(
            "{}",
            serde_json::json!({ "outputs": outputs, "key": entry.key })
        );
    } else {
        for (name, path) in &outputs {
            out!("{name}\t{}", path.as_str().unwrap_or(""));
        }
    }
    0
}

fn cmd_stages(json: bool, markdown: bool) -> i32 {
    let registry = crate::stages::registry();
    if json {
        let kinds: Vec<serde_json::Value> = registry.kinds().map(kind_json).collect();
        out!(
            "{}",
            serde_json::to_string_pretty(&kinds).unwrap_or_default()
        );
        return 0;
    }
    let mut out = std::io::stdout().lock();
    for kind in registry.kinds() {
        let value = kind_json(kind);
        if markdown {
            let _ = writeln!(out, "### `{}`\n\n{}\n", kind.kind(), kind.doc());
            let _ = writeln!(
                out,
                "- scope: {}; service: {}",
                value["scope"].as_str().unwrap_or(""),
                kind.service_role().unwrap_or("none")
            );
            let _ = writeln!(out, "- inputs: {}", ports_text(&value["inputs"]));
            let _ = writeln!(out, "- outputs: {}\n", ports_text(&value["outputs"]));
            let _ = writeln!(out, "| param | type | default | doc |\n|---|---|---|---|");
            for p in kind.param_docs() {
                let _ = writeln!(
                    out,
                    "| `{}` | `{}` | `{}` | {} |",
                    p.name, p.ty, p.default, p.doc
                );
            }
            let _ = writeln!(out);
        } else {
            let _ = writeln!(
                out,
                "{} (v{}, per {}{})",
                kind.kind(),
                kind.version(),
                value["scope"].as_str().unwrap_or(""),
                kind.service_role()
                    .map(|r| format!(", service: {r}"))
                    .unwrap_or_default()
            );
            let _ = writeln!(out, "  {}", kind.doc());
            let _ = writeln!(out, "  inputs:  {}", ports_text(&value["inputs"]));
            let _ = writeln!(out, "  outputs: {}", ports_text(&value["outputs"]));
            for p in kind.param_docs() {
                let _ = writeln!(
                    out,
                    "  param {} : {} = {}\n      {}",
                    p.name, p.ty, p.default, p.doc
                );
            }
            let _ = writeln!(out);
        }
    }
    0
}

fn ports_text(ports: &serde_json::Value) -> String {
    match ports {
        serde_json::Value::Array(ports) if !ports.is_empty() => ports
            .iter()
            .map(|p| {
                format!(
                    "`{}` ({}{})",
                    p["name"].as_str().unwrap_or(""),
                    p["type"].as_str().unwrap_or(""),
                    if p["optional"].as_bool() == Some(true) {
                        ", optional"
                    } else {
                        ""
                    }
                )
            })
            .collect::<Vec<_>>()
            .join(", "),
        serde_json::Value::String(s) => s.clone(),
        _ => "(none)".into(),
    }
}

fn kind_json(kind: &dyn crate::stage::ErasedStage) -> serde_json::Value {
    let defaults = kind.parse_params(serde_json::json!({})).ok();
    let inputs = defaults
        .as_ref()
        .map(|p| match kind.inputs(&**p) {
            Some(ports) => serde_json::to_value(ports).unwrap_or_default(),
            None => serde_json::Value::String("any".into()),
        })
        .unwrap_or_else(|| serde_json::Value::String("any".into()));
    let outputs = defaults
        .as_ref()
        .map(|p| serde_json::to_value(kind.outputs(&**p)).unwrap_or_default())
        .unwrap_or_else(|| serde_json::Value::String("from params".into()));
    let outputs = match &outputs {
        serde_json::Value::Array(a) if a.is_empty() && kind.kind() == "command" => {
            serde_json::Value::String("from `outputs`".into())
        }
        _ => outputs,
    };
    serde_json::json!({
        "kind": kind.kind(),
        "version": kind.version(),
        "doc": kind.doc(),
        "scope": match kind.scope() { crate::stage::Scope::Item => "item", crate::stage::Scope::Run => "run" },
        "service": kind.service_role(),
        "inputs": inputs,
        "outputs": outputs,
        "params": kind.param_docs(),
    })
}

fn cmd_verify(args: &WorkflowArgs) -> i32 {
    let workflow = match load(args) {
        Ok(wf) => wf,
        Err(code) => return code,
    };
    let store = match crate::cache::Store::open(&workflow.cache_dir) {
        Ok(store) => store,
        Err(err) => {
            eprintln!("error: {err}");
            return 1;
        }
    };
    let report = store.verify();
    for path in &report.corrupt_blobs {
        out!("corrupt blob: {}", path.display());
    }
    for (key, stage, item, reason) in &report.bad_entries {
        out!(
            "bad entry {}: stage `{stage}` of item `{item}`: {reason}",
            &key[..key.len().min(12)]
        );
    }
    out!(
        "verified {} blobs and {} entries: {}",
        report.blobs,
        report.entries,
        if report.is_clean() {
            "clean".to_string()
        } else {
            format!(
                "{} corrupt blobs, {} bad entries (the next run recomputes them)",
                report.corrupt_blobs.len(),
                report.bad_entries.len()
            )
        }
    );
    if report.is_clean() { 0 } else { 1 }
}

fn cmd_gc(args: &WorkflowArgs, max_size: Option<&str>) -> i32 {
    let workflow = match load(args) {
        Ok(wf) => wf,
        Err(code) => return code,
    };
    let cap = match max_size.map(crate::cache::parse_size).transpose() {
        Ok(cap) => cap,
        Err(err) => {
            eprintln!("error: `--max-size`: {err}");
            return EXIT_INVALID;
        }
    };
    let store = match crate::cache::Store::open(&workflow.cache_dir) {
        Ok(store) => store,
        Err(err) => {
            eprintln!("error: {err}");
            return 1;
        }
    };
    let report = store.gc(cap);
    out!(
        "removed {} entries and {} blobs ({} bytes); {} bytes kept",
        report.entries_removed,
        report.blobs_removed,
        report.bytes_freed,
        report.bytes_kept
    );
    if report.over_cap_by > 0 {
        out!(
            "still {} bytes over the cap: the rest is needed by the latest runs",
            report.over_cap_by
        );
    }
    0
}

fn library(dirs: &[PathBuf]) -> Result<crate::material::library::Library, i32> {
    let mut library = crate::material::library::Library::embedded().map_err(|err| {
        eprintln!("error: the embedded material library: {err}");
        1
    })?;
    for dir in dirs {
        library =
            crate::material::library::Library::with_user_dir_onto(library, dir).map_err(|err| {
                eprintln!("error: {err}");
                EXIT_INVALID
            })?;
    }
    Ok(library)
}

fn cmd_materials(dirs: &[PathBuf], command: MaterialsCommand) -> i32 {
    use crate::material::commands;
    let library = match library(dirs) {
        Ok(library) => library,
        Err(code) => return code,
    };
    let mut out = std::io::stdout().lock();
    let result = match command {
        MaterialsCommand::List { json } => commands::list(&library, json, &mut out),
        MaterialsCommand::Render {
            material,
            size,
            out: dir,
        } => commands::render(&library, &material, size, &dir).map(|written| {
            for path in written {
                let _ = writeln!(out, "{}", path.display());
            }
        }),
        MaterialsCommand::Sheet { out: path, thumb } => commands::sheet(&library, &path, thumb)
            .map(|()| {
                let _ = writeln!(out, "{}", path.display());
            }),
        MaterialsCommand::Fit {
            material,
            perturb,
            iters,
            size,
            seed,
        } => {
            let options = crate::material::fit::FitOptions {
                perturb,
                iters,
                size,
                seed,
                ..Default::default()
            };
            commands::fit(&library, &material, &options, &mut out).map(|_| ())
        }
    };
    match result {
        Ok(()) => 0,
        Err(commands::CommandError::Io(err)) if err.kind() == std::io::ErrorKind::BrokenPipe => {
            crate::util::stdout_failed(&err)
        }
        Err(err) => {
            eprintln!("error: {err}");
            match err {
                commands::CommandError::Io(_) | commands::CommandError::Png(_) => 1,
                _ => EXIT_INVALID,
            }
        }
    }
}

fn cmd_bench(dirs: &[PathBuf], command: BenchCommand) -> i32 {
    match command {
        BenchCommand::Raycast {
            mesh,
            views,
            size,
            export,
        } => {
            let mut options = crate::geometry::bench::RaycastBenchOptions::new(mesh);
            options.views = views;
            options.size = size;
            options.export = export;
            match crate::geometry::bench::raycast(&options) {
                Ok(report) => {
                    out!("{report}");
                    0
                }
                Err(err) => {
                    eprintln!("error: {err}");
                    EXIT_INVALID
                }
            }
        }
        BenchCommand::Optimize {
            mesh,
            views,
            size,
            iterations,
            repeats,
            no_full_fit,
            export,
        } => {
            let library = match library(dirs) {
                Ok(library) => library,
                Err(code) => return code,
            };
            if views == 0 || !(16..=4096).contains(&size) || iterations < 2 {
                eprintln!(
                    "error: `--views` must be >= 1, `--size` in [16, 4096], `--iterations` >= 2"
                );
                return EXIT_INVALID;
            }
            let mesh = match crate::geometry::load(&mesh, &crate::geometry::LoadOptions::default())
            {
                Ok((mesh, _)) => mesh,
                Err(err) => {
                    eprintln!("error: `{}`: {err}", mesh.display());
                    return EXIT_INVALID;
                }
            };
            let options = crate::optim::bench::OptimizeBenchOptions {
                views,
                size,
                iterations,
                repeats,
                full_fit: !no_full_fit,
                export,
            };
            let extractor = crate::features::Builtin::new();
            match crate::optim::bench::bench_optimize(&mesh, &library, &extractor, &options) {
                Ok(report) => {
                    crate::util::write_stdout(&report.to_string());
                    0
                }
                Err(err) => {
                    eprintln!("error: {err}");
                    1
                }
            }
        }
        BenchCommand::Demo {
            baseline,
            workflow,
            runs,
            jobs,
            set,
            keep,
        } => {
            let candidate = match std::env::current_exe() {
                Ok(path) => path,
                Err(err) => {
                    eprintln!("error: cannot find this binary: {err}");
                    return 1;
                }
            };
            if runs == 0 || jobs == Some(0) {
                eprintln!("error: `--runs` and `--jobs` must be at least 1");
                return EXIT_INVALID;
            }
            let options = crate::demo_bench::DemoBenchOptions {
                baseline,
                candidate,
                workflow,
                runs,
                jobs,
                set,
                keep,
            };
            match crate::demo_bench::bench_demo(&options, |line| eprintln!("{line}")) {
                Ok(report) => {
                    crate::util::write_stdout(&report);
                    0
                }
                Err(err) => {
                    eprintln!("error: {err}");
                    1
                }
            }
        }
        BenchCommand::Previews {
            baseline,
            candidate,
        } => match crate::demo_bench::compare_previews(&baseline, &candidate) {
            Ok(rows) if rows.is_empty() => {
                eprintln!(
                    "error: no `<item>/relight/*.png` under `{}`",
                    candidate.display()
                );
                EXIT_INVALID
            }
            Ok(rows) => {
                crate::util::write_stdout(&crate::demo_bench::format_psnr(&rows));
                0
            }
            Err(err) => {
                eprintln!("error: {err}");
                1
            }
        },
        BenchCommand::Materials { material } => {
            let library = match library(dirs) {
                Ok(library) => library,
                Err(code) => return code,
            };
            match crate::material::commands::bench(
                &library,
                material.as_deref(),
                &mut std::io::stdout().lock(),
            ) {
                Ok(()) => 0,
                Err(err) => {
                    eprintln!("error: {err}");
                    1
                }
            }
        }
    }
}

fn cmd_eval(dirs: &[PathBuf], command: EvalCommand) -> i32 {
    match command {
        EvalCommand::Run {
            workflow,
            csv,
            resolution,
            samples,
        } => cmd_eval_run(&workflow, csv.as_deref(), resolution, samples),
        EvalCommand::Recover {
            mesh,
            parts_materials,
            csv,
            out,
            perturb,
            start_from_other,
            light_jitter,
            start_uv_factor,
            light_warmup_iters,
            coarse_sigma,
            fit,
            seed,
        } => {
            let library = match library(dirs) {
                Ok(library) => library,
                Err(code) => return code,
            };
            let base = crate::optim::fit::FitOptions {
                light_warmup_iters,
                coarse_sigma,
                ..crate::optim::fit::FitOptions::known_room()
            };
            let fit = match override_fit_options(base, &fit) {
                Ok(fit) => fit,
                Err(err) => {
                    eprintln!("error: `--fit`: {err}");
                    return EXIT_INVALID;
                }
            };
            let mut assignments = Vec::new();
            for pair in &parts_materials {
                let Some((part, material)) = pair.split_once('=') else {
                    eprintln!("error: `{pair}`: expected PART=MATERIAL");
                    return EXIT_INVALID;
                };
                assignments.push((part.trim().to_string(), material.trim().to_string()));
            }
            let args = crate::eval::command::RecoverArgs {
                meshes: mesh,
                options: crate::eval::recover::RecoverOptions {
                    assignments,
                    perturb,
                    start_from_other,
                    light_jitter,
                    start_uv_factor,
                    seed,
                    fit,
                    ..Default::default()
                },
                csv,
                out,
            };
            match crate::eval::command::recover_command(
                &args,
                &library,
                &mut std::io::stdout().lock(),
            ) {
                Ok(()) => 0,
                Err(err) => {
                    eprintln!("error: {err}");
                    1
                }
            }
        }
    }
}

/// `base` with each `KEY=VALUE` of `sets` (a TOML value at a dotted key of
/// [`crate::optim::fit::FitOptions`]) put in.
fn override_fit_options(
    base: crate::optim::fit::FitOptions,
    sets: &[String],
) -> Result<crate::optim::fit::FitOptions, String> {
    fn merge(into: &mut toml::Table, from: toml::Table) {
        for (key, value) in from {
            match (into.get_mut(&key), value) {
                (Some(toml::Value::Table(a)), toml::Value::Table(b)) => merge(a, b),
                (_, value) => {
                    into.insert(key, value);
                }
            }
        }
    }
    if sets.is_empty() {
        return Ok(base);
    }
    let mut table = toml::Table::try_from(&base).map_err(|e| e.to_string())?;
    for set in sets {
        let Some((key, value)) = set.split_once('=') else {
            return Err(format!("`{set}`: expected KEY=VALUE"));
        };
        let line: toml::Table = toml::from_str(&format!("{} = {}", key.trim(), value.trim()))
            .map_err(|e| format!("`{set}`: {}", e.message()))?;
        merge(&mut table, line);
    }
    table
        .try_into()
        .map_err(|e: toml::de::Error| e.message().to_string())
}

fn cmd_eval_run(
    args: &WorkflowArgs,
    csv: Option<&std::path::Path>,
    resolution: u32,
    samples: u32,
) -> i32 {
    use crate::eval::table;
    let workflow = match load(args) {
        Ok(wf) => wf,
        Err(code) => return code,
    };
    if !(1..=4096).contains(&resolution) || !(1..=1024).contains(&samples) {
        eprintln!("error: `--resolution` must be in [1, 4096] and `--samples` in [1, 1024]");
        return EXIT_INVALID;
    }
    let options = table::RelitOptions {
        resolution,
        samples,
        ..Default::default()
    };
    let result = match table::evaluate(&workflow, &options) {
        Ok(result) => result,
        Err(err) => {
            eprintln!("error: {err}");
            return match err {
                table::EvalError::Session(_) => EXIT_INVALID,
                _ => 1,
            };
        }
    };
    let _ = table::print_table(&result, &mut std::io::stdout().lock());
    let path = csv.map_or_else(
        || workflow.out_dir.join("eval.csv"),
        std::path::Path::to_path_buf,
    );
    match table::write_csv(&result, &path) {
        Ok(()) => {
            out!("{}", path.display());
            0
        }
        Err(err) => {
            eprintln!("error: {err}");
            1
        }
    }
}

fn cmd_report(args: &WorkflowArgs, out: Option<&std::path::Path>) -> i32 {
    let workflow = match load(args) {
        Ok(wf) => wf,
        Err(code) => return code,
    };
    match crate::report::write(&workflow, out) {
        Ok(summary) => {
            out!(
                "{} ({} items, {} images)",
                summary.index.display(),
                summary.items,
                summary.images
            );
            0
        }
        Err(err) => {
            eprintln!("error: {err}");
            1
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optim::fit::FitOptions;

    #[test]
    fn fit_overrides_set_nested_and_top_level_keys() {
        let sets = [
            "prior.weight = 1e-4".to_string(),
            "joint_iters=7".to_string(),
        ];
        let fit = override_fit_options(FitOptions::default(), &sets).unwrap();
        assert_eq!(fit.prior.weight, 1e-4);
        assert_eq!(fit.joint_iters, 7);
        // Everything else keeps the base's values.
        let base = FitOptions::default();
        assert_eq!(fit.prior.material_sigma, base.prior.material_sigma);
        assert_eq!(fit.material_iters, base.material_iters);
    }

    #[test]
    fn fit_overrides_reject_unknown_keys_and_bad_values() {
        let unknown = override_fit_options(FitOptions::default(), &["prior.wieght=1".into()]);
        assert!(unknown.unwrap_err().contains("wieght"));
        let bad = override_fit_options(FitOptions::default(), &["joint_iters=ten".into()]);
        assert!(bad.unwrap_err().contains("joint_iters=ten"));
        let no_value = override_fit_options(FitOptions::default(), &["joint_iters".into()]);
        assert!(no_value.unwrap_err().contains("KEY=VALUE"));
    }
}
