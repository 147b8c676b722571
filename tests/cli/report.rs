//! `report`: a static page whose links all resolve, with every string from
//! items and outputs escaped.

use crate::support::Project;

/// A 2x2 red PNG.
const PNG_BASE64: &str = "iVBORw0KGgoAAAANSUhEUgAAAAIAAAACCAIAAAD91JpzAAAAFklEQVR4nGP4z8DAwMDAxMDAwMDAAAANBwEBmBS4kwAAAABJRU5ErkJggg==";

#[test]
fn the_report_links_its_images_and_escapes_what_items_say() {
    let project = Project::new();
    project.file(
        "items.jsonl",
        "{\"id\": \"a\", \"object\": \"<script>alert(1)</script>\"}\n{\"id\": \"b\", \"object\": \"chair\"}\n",
    );
    project.file(
        "wf.toml",
        &format!(
            r#"
[workflow]
name = "r"
cache = "cache"
out = "out"
[dataset]
kind = "manifest"
path = "items.jsonl"
[stage.picture]
kind = "command"
params = {{ argv = ["sh", "-c", "echo {PNG_BASE64} | base64 -d > {{output.img}}"], outputs = ["img"], output_types = {{ img = "image" }} }}
[stage.answer]
kind = "command"
params = {{ argv = ["sh", "-c", "printf '{{\"parts\": [{{\"name\": \"%s\", \"categories\": [\"wood\"]}}]}}' \"$0\" > {{output.answers}}", "{{item.object}}"], outputs = ["answers"], output_types = {{ answers = "json" }} }}
[stage.broken]
kind = "command"
params = {{ argv = ["sh", "-c", "test {{item.id}} = a && exit 4; echo > {{output.r}}"], outputs = ["r"] }}
"#
        ),
    );
    let run = project.run(&["run", "wf.toml", "--json"]);
    assert_eq!(run.code(), 1);
    let report = project.run(&["report", "wf.toml"]).success();
    assert!(
        report.stdout().contains("index.html (2 items"),
        "{}",
        report.stdout()
    );
    let index = project.path("out/report/index.html");
    let html = std::fs::read_to_string(&index).unwrap();
    assert!(!html.contains("<script>"), "unescaped item text");
    assert!(html.contains("&lt;script&gt;alert(1)&lt;/script&gt;"));
    assert!(
        html.contains("exited with code 4"),
        "the failure and its reason are listed"
    );
    assert!(
        html.contains("<td>wood</td>"),
        "agent-shaped JSON becomes a table"
    );
    let mut images = 0;
    for piece in html.split("src=\"").skip(1) {
        let link = piece.split('"').next().unwrap();
        let target = project.path("out/report").join(link);
        assert!(target.is_file(), "broken link `{link}`");
        assert!(std::fs::metadata(&target).unwrap().len() > 0);
        images += 1;
    }
    assert_eq!(images, 2, "one picture per item");
}
