//! Progress: an indicatif bar on a terminal (items done/total with ETA, the
//! stages running now, cached vs ran), plain lines otherwise, nothing with `-q`.

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// How progress is shown.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum ProgressMode {
    /// A bar on a terminal, plain lines otherwise.
    #[default]
    Auto,
    /// Plain lines on stderr.
    Plain,
    /// Failures only.
    Quiet,
}

#[derive(Debug, Default, Clone, Copy)]
pub struct Counts {
    pub ran: usize,
    pub cached: usize,
    pub skipped: usize,
    pub failed: usize,
    pub items_done: usize,
}

struct State {
    counts: Counts,
    running: BTreeMap<String, usize>,
}

pub struct Progress {
    bar: Option<ProgressBar>,
    plain: bool,
    total: usize,
    state: Mutex<State>,
}

impl Progress {
    pub fn new(mode: ProgressMode, items: usize) -> Self {
        let terminal = std::io::stderr().is_terminal();
        let bar = (mode == ProgressMode::Auto && terminal).then(|| {
            let bar = ProgressBar::with_draw_target(Some(items as u64), ProgressDrawTarget::stderr());
            let colour = std::env::var_os("NO_COLOR").is_none();
            let template = if colour {
                "{spinner:.cyan} [{elapsed_precise}] {bar:30.cyan/blue} {pos}/{len} items (eta {eta}) {msg}"
            } else {
                "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} items (eta {eta}) {msg}"
            };
            if let Ok(style) = ProgressStyle::with_template(template) {
                bar.set_style(style.progress_chars("=> "));
            }
            bar.enable_steady_tick(Duration::from_millis(200));
            bar
        });
        Self {
            bar,
            plain: mode == ProgressMode::Plain || (mode == ProgressMode::Auto && !terminal),
            total: items,
            state: Mutex::new(State {
                counts: Counts::default(),
                running: BTreeMap::new(),
            }),
        }
    }

    fn with<R>(&self, f: impl FnOnce(&mut State) -> R) -> R {
        let mut state = self.state.lock().unwrap_or_else(|p| p.into_inner());
        f(&mut state)
    }

    fn refresh(&self, state: &State) {
        if let Some(bar) = &self.bar {
            let running: Vec<String> = state
                .running
                .iter()
                .filter(|(_, n)| **n > 0)
                .map(|(s, n)| {
                    if *n > 1 {
                        format!("{s}x{n}")
                    } else {
                        s.clone()
                    }
                })
                .collect();
            let c = state.counts;
            bar.set_message(format!(
                "| ran {} cached {} failed {} | {}",
                c.ran,
                c.cached,
                c.failed,
                running.join(" ")
            ));
        }
    }

    pub fn item_started(&self, _item: &str) {}

    pub fn item_finished(&self, item: &str) {
        let done = self.with(|s| {
            s.counts.items_done += 1;
            s.counts.items_done
        });
        if let Some(bar) = &self.bar {
            bar.inc(1);
        } else if self.plain {
            eprintln!("[{done}/{}] item `{item}` done", self.total);
        }
    }

    pub fn stage_started(&self, stage: &str) {
        self.with(|s| {
            *s.running.entry(stage.to_string()).or_default() += 1;
            self.refresh(s);
        });
    }

    pub fn stage_stopped(&self, stage: &str) {
        self.with(|s| {
            if let Some(n) = s.running.get_mut(stage) {
                *n = n.saturating_sub(1);
            }
            self.refresh(s);
        });
    }

    pub fn done(&self, _stage: &str, cached: bool) {
        self.with(|s| {
            if cached {
                s.counts.cached += 1;
            } else {
                s.counts.ran += 1;
            }
            self.refresh(s);
        });
    }

    pub fn skipped(&self) {
        self.with(|s| s.counts.skipped += 1);
    }

    pub fn failed(&self, item: &str, stage: &str, message: &str) {
        self.with(|s| {
            s.counts.failed += 1;
            self.refresh(s);
        });
        let first_line = message.lines().next().unwrap_or("");
        let line = format!("failed: item `{item}`, stage `{stage}`: {first_line}");
        match &self.bar {
            Some(bar) => bar.println(line),
            None => eprintln!("{line}"),
        }
    }

    pub fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }

    pub fn counts(&self) -> Counts {
        self.with(|s| s.counts)
    }
}
