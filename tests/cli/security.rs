//! Security: secrets stay out of everything a run writes, item text stays
//! text, item ids and paths stay inside the cache and out folders, service
//! addresses come only from the workflow, and the report escapes what
//! services say.

use std::collections::BTreeMap;

use crate::fake_a1111::{FakeA1111, image_answer, references_workflow, write_views};
use crate::harness::{blob, files_containing, read_entry};
use crate::support::{Project, Run};

const KEY_VAR: &str = "TEXPRO_HARDENING_TEST_KEY";

/// A key that cannot occur by chance in anything else.
fn secret() -> String {
    format!(
        "sk-hardening-{}",
        texpro_flow::util::sha256_hex(format!("{:?}", std::time::SystemTime::now()).as_bytes())
    )
}

#[test]
fn an_api_key_reaches_the_server_and_nothing_that_a_run_writes() {
    let key = secret();
    // A server that wants the key, and that echoes it back in its error
    // bodies, as real APIs do ("Incorrect API key provided: sk-...").
    let expected_auth = format!("Bearer {key}");
    let server = {
        FakeA1111::start(move |seen| {
            let prompt = seen.body["prompt"].as_str().unwrap_or("");
            if prompt.contains("rejected") {
                let auth = seen.authorization.clone().unwrap_or_default();
                let body = serde_json::json!({"error": format!("invalid key in `{auth}`"), "detail": auth});
                return (401, "application/json", body.to_string().into_bytes());
            }
            image_answer(
                seen,
                &serde_json::json!({"sd_model_name": "<script>alert('reply')</script>", "seed": 1}),
            )
        })
    };
    // An item that points at another server: it must never be called.
    let decoy = FakeA1111::start(|_| (500, "text/plain", b"decoy".to_vec()));
    let project = Project::new();
    write_views(&project.path("fixture"), None);
    project.file(
        "items.jsonl",
        &format!(
            "{}\n{}\n",
            serde_json::json!({"id": "ok", "prompt": "a walnut chair <script>alert('item')</script>",
                               "url": decoy.url, "service_url": decoy.url, "api_key_env": "PATH"}),
            serde_json::json!({"id": "bad", "prompt": "a rejected chair"}),
        ),
    );
    project.file(
        "wf.toml",
        &references_workflow(&project.path("fixture"), &server.url, Some(KEY_VAR)),
    );
    let with_key = |args: &[&str]| -> Run {
        Run {
            output: project
                .command(args)
                .env(KEY_VAR, &key)
                .env("RUST_LOG", "trace")
                .output()
                .unwrap(),
        }
    };
    let mut transcripts = Vec::new();
    let run = with_key(&["run", "wf.toml", "--json"]);
    assert_eq!(run.code(), 1, "{}", run.stderr());
    let summary = run.summary();
    assert_eq!(summary["failures"][0]["item"], "bad", "{summary}");
    let error = summary["failures"][0]["error"].as_str().unwrap();
    assert!(error.contains("401"), "{error}");
    assert!(
        error.contains("[redacted]"),
        "the echoed key was not scrubbed: {error}"
    );
    transcripts.push(run);
    for args in [
        &["run", "wf.toml", "--json"][..],
        &["plan", "wf.toml", "--json"],
        &[
            "explain",
            "wf.toml",
            "--item",
            "ok",
            "--stage",
            "references",
        ],
        &[
            "show",
            "wf.toml",
            "--item",
            "ok",
            "--stage",
            "references",
            "--json",
        ],
        &["status", "wf.toml"],
        &["verify", "wf.toml"],
        &["report", "wf.toml"],
    ] {
        transcripts.push(with_key(args));
    }

    // The key did its job...
    let seen = server.seen();
    assert!(seen.len() >= 2, "{seen:?}");
    assert!(
        seen.iter().all(|s| s.path == "/sdapi/v1/txt2img"),
        "{seen:?}"
    );
    assert!(
        seen.iter()
            .all(|s| s.authorization.as_deref() == Some(expected_auth.as_str()))
    );
    // ...and went nowhere else: not the cache (entries, keys, blobs, logs,
    // ledgers), not the outputs, not the report, not what was printed.
    let leaks = files_containing(project.dir.path(), key.as_bytes());
    assert!(leaks.is_empty(), "the key leaked into {leaks:?}");
    for run in &transcripts {
        assert!(!run.stdout().contains(&key) && !run.stderr().contains(&key));
    }
    // The item's own `url` fields were data, not addresses.
    assert!(
        decoy.seen().is_empty(),
        "a dataset item redirected a service call"
    );

    // The report shows what the service said, escaped.
    let html = std::fs::read_to_string(project.path("out/report/index.html")).unwrap();
    assert!(
        html.contains("&lt;script&gt;alert(&#39;reply&#39;)"),
        "the reply is not shown"
    );
    assert!(
        html.contains("&lt;script&gt;alert(&#39;item&#39;)"),
        "the prompt is not shown"
    );
    assert!(!html.contains("<script"), "unescaped markup in the report");
}

/// The stdout log of the entry of `stage` for `item`.
fn stdout_of(project: &Project, workflow: &str, item: &str, stage: &str) -> Vec<u8> {
    let cache = project.path("cache");
    let refs: BTreeMap<String, String> = serde_json::from_slice(
        &std::fs::read(cache.join(format!("refs/{workflow}/{item}.json"))).unwrap(),
    )
    .unwrap();
    let entry = read_entry(&cache, &refs[stage]);
    blob(&cache, entry["logs"]["stdout"]["digest"].as_str().unwrap())
}

#[test]
fn shell_syntax_in_item_fields_stays_text() {
    let evil = [
        "; rm -rf ~",
        "$(touch pwned)",
        "`touch pwned`",
        "| touch pwned",
        "&& touch pwned",
        "x\ntouch pwned",
        "'; touch pwned; '",
        "\"; touch pwned; \"",
        "--output=pwned",
        "${HOME}",
        "> pwned",
    ];
    let project = Project::new();
    let home = project.path("home");
    std::fs::create_dir_all(&home).unwrap();
    std::fs::write(home.join("canary"), "still here").unwrap();
    let lines: Vec<String> = evil
        .iter()
        .enumerate()
        .map(|(i, text)| serde_json::json!({"id": format!("e{i}"), "text": text}).to_string())
        .collect();
    project.file("items.jsonl", &(lines.join("\n") + "\n"));
    project.file(
        "wf.toml",
        r#"
[workflow]
name = "shell"
cache = "cache"
[dataset]
kind = "manifest"
path = "items.jsonl"

# No shell: the field is one argument of printf.
[stage.direct]
kind = "command"
params = { argv = ["printf", "[%s]", "{item.text}"] }

# A shell, with the field passed as a positional parameter: still text.
[stage.quoted]
kind = "command"
params = { argv = ["sh", "-c", "printf '[%s]' \"$1\" > {output.r}", "sh", "{item.text}"], outputs = ["r"] }
"#,
    );
    let run = project
        .command(&["run", "wf.toml", "--json"])
        .env("HOME", &home)
        .output()
        .unwrap();
    let run = Run { output: run };
    assert_eq!(
        run.counts(),
        (2 * evil.len() as u64, 0, 0, 0),
        "{}",
        run.stderr()
    );
    let outputs = crate::harness::cached_outputs(&project.path("cache"), "shell");
    for (i, text) in evil.iter().enumerate() {
        let item = format!("e{i}");
        let want = format!("[{text}]").into_bytes();
        assert_eq!(
            stdout_of(&project, "shell", &item, "direct"),
            want,
            "{text:?}"
        );
        assert_eq!(
            outputs[&(item.clone(), "quoted".to_string())]["r"],
            want,
            "{text:?}"
        );
    }
    assert!(
        crate::support::tree(project.dir.path())
            .iter()
            .all(|(path, _)| !path.contains("pwned")),
        "a field ran as a command"
    );
    assert_eq!(
        std::fs::read_to_string(home.join("canary")).unwrap(),
        "still here"
    );
}

#[test]
fn item_ids_and_paths_cannot_leave_the_cache_and_out_folders() {
    let project = Project::new();
    let root = project.path("p");
    let ids = [
        "../../escape",
        "/etc/evil",
        "..",
        ".",
        "a/b",
        "a\\b",
        "-rf",
        ".hidden",
        "nul\u{0}byte",
        "tab\there",
        "c:evil",
        &"x".repeat(201),
        "",
    ];
    let mut lines: Vec<String> = ids
        .iter()
        .map(|id| serde_json::json!({"id": id}).to_string())
        .collect();
    lines.push(serde_json::json!({"id": "fine", "mesh": "../../outside.obj"}).to_string());
    project.file("p/items.jsonl", &(lines.join("\n") + "\n"));
    project.file(
        "p/wf.toml",
        r#"
[workflow]
name = "ids"
cache = "cache"
out = "out"
[dataset]
kind = "manifest"
path = "items.jsonl"
[stage.a]
kind = "command"
params = { argv = ["sh", "-c", "echo {item.id} > {output.r}"], outputs = ["r"] }
"#,
    );
    let run = project.run(&["run", "p/wf.toml", "--json"]);
    assert_eq!(run.code(), 1);
    let (ran, _, failed, _) = run.counts();
    assert_eq!(ran, 1, "only `fine` is a usable id");
    assert_eq!(failed as usize, ids.len(), "{}", run.summary()["failures"]);
    let failures = run.summary()["failures"].to_string();
    assert!(
        failures.contains("ids must be safe file names"),
        "{failures}"
    );
    assert!(failures.contains("at most 200"), "{failures}");
    // Nothing was written next to the project folder.
    let top: Vec<String> = std::fs::read_dir(project.dir.path())
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(top, ["p"]);
    let refs: Vec<String> = std::fs::read_dir(root.join("cache/refs/ids"))
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(refs, ["fine.json"]);

    // Paths in items resolve inside the dataset root unless the workflow says otherwise.
    let table = serde_json::json!({"kind": "manifest", "path": root.join("items.jsonl")});
    let items = texpro_flow::dataset::load(&table, &root.join("cache")).unwrap();
    let fine = items.items.iter().find(|i| i.id == "fine").unwrap();
    let err = fine.path_field("mesh").unwrap_err().to_string();
    assert!(
        err.contains("item `fine`: path `../../outside.obj` leaves the dataset root"),
        "{err}"
    );
}
