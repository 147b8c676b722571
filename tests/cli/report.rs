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

/// The report in headless Chromium (Debian's `chromium`): it renders with no
/// server and its screenshot is not blank. Skipped, loudly, when Chromium is
/// not installed, unless `TEXPRO_REQUIRE_BROWSER=1` (set by `.ci/run`).
#[test]
fn the_report_renders_in_headless_chromium() {
    let browser = ["/usr/bin/chromium", "/usr/bin/chromium-browser"]
        .into_iter()
        .find(|p| std::path::Path::new(p).exists());
    let Some(browser) = browser else {
        assert_ne!(
            std::env::var("TEXPRO_REQUIRE_BROWSER").as_deref(),
            Ok("1"),
            "TEXPRO_REQUIRE_BROWSER=1 but no chromium is installed"
        );
        eprintln!("SKIPPED: no chromium; `apt-get install chromium` to run the browser test");
        return;
    };
    let project = Project::new();
    project.file("items.jsonl", "{\"id\": \"a\", \"object\": \"chair\"}\n");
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
"#
        ),
    );
    project.run(&["run", "wf.toml", "--json"]).success();
    project.run(&["report", "wf.toml"]).success();
    let index = project.path("out/report/index.html");
    let shot = project.path("shot.png");
    let profile = project.path("profile");
    let output = std::process::Command::new(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--hide-scrollbars",
            "--window-size=1200,900",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg(format!("--screenshot={}", shot.display()))
        .arg(format!("file://{}", index.display()))
        .output()
        .unwrap();
    assert!(
        shot.is_file(),
        "no screenshot: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let image = image::open(&shot).unwrap().to_rgb8();
    let dark = image
        .pixels()
        .filter(|p| p.0.iter().all(|&c| c < 128))
        .count();
    let red = image
        .pixels()
        .filter(|p| p.0[0] > 180 && p.0[1] < 80 && p.0[2] < 80)
        .count();
    assert!(dark > 200, "the page shows no text ({dark} dark pixels)");
    assert!(
        red > 1000,
        "the red test image is not displayed ({red} red pixels)"
    );
    if let Ok(keep) = std::env::var("TEXPRO_KEEP_SCREENSHOT") {
        let _ = std::fs::copy(&shot, keep);
    }
}
