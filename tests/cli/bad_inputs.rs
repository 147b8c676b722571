//! The corpus of malformed workflow files under `tests/bad/workflows/`: each
//! file names the messages it must produce in `# expect:` lines; each must
//! exit with code 2, point at its location, and never panic.

use crate::support::Project;

#[test]
fn every_malformed_workflow_gets_its_own_located_error() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/bad/workflows");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    files.sort();
    assert!(
        files.len() >= 15,
        "only {} malformed workflows",
        files.len()
    );
    let project = Project::new();
    project.manifest("items.jsonl", 1);
    let mut failures = Vec::new();
    for file in &files {
        let text = std::fs::read_to_string(file).unwrap();
        let expected: Vec<&str> = text
            .lines()
            .filter_map(|l| l.strip_prefix("# expect: "))
            .collect();
        assert!(
            !expected.is_empty(),
            "{} has no `# expect:` line",
            file.display()
        );
        let name = file.file_name().unwrap().to_string_lossy().into_owned();
        project.file(&name, &text);
        let run = project.run(&["plan", &name]);
        let stderr = run.stderr();
        let mut problems = Vec::new();
        if run.code() != 2 {
            problems.push(format!("exit code {} instead of 2", run.code()));
        }
        if stderr.contains("panicked") {
            problems.push("panicked".to_string());
        }
        for want in &expected {
            if !stderr.contains(want) {
                problems.push(format!("missing `{want}`"));
            }
        }
        if !stderr.contains("-->") {
            problems.push("no location".to_string());
        }
        if !problems.is_empty() {
            failures.push(format!("{name}: {}\n{stderr}", problems.join("; ")));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n\n"));
}
