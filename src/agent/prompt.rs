//! The prompt the agent sees: an image that marks one part, and a text rendered
//! from a template shared by all parts of an item.

use super::Categories;
use crate::imaging::{ImagingError, Mask, blend_mask, hconcat};
use image::RgbImage;

/// The template shipped with the crate (`prompts/material_agent.md`).
pub const DEFAULT_TEMPLATE: &str = include_str!("../../prompts/material_agent.md");

/// The colour of the overlay that marks the part; the template calls it red.
pub const MARK_COLOR: [u8; 3] = [255, 0, 0];

/// Opacity of the overlay: strong enough to see at a glance, weak enough that
/// the texture under it stays visible.
pub const DEFAULT_MARK_ALPHA: f32 = 0.5;

/// The prompt image (appendix "Material Agent Prompt Design", scheme iv): the
/// part mask blended onto the reference on the left, the unmarked reference on
/// the right.
pub fn prompt_image(
    reference: &RgbImage,
    mask: &Mask,
    alpha: f32,
) -> Result<RgbImage, ImagingError> {
    let marked = blend_mask(reference, mask, MARK_COLOR, alpha)?;
    Ok(hconcat(&marked, reference))
}

/// A problem with a prompt template.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum TemplateError {
    /// The template lacks one of its section headings.
    #[error("prompt template has no `{0}` section (a line of its own)")]
    MissingSection(&'static str),
    /// The template never mentions a placeholder it must use.
    #[error("prompt template never uses `{0}`")]
    MissingPlaceholder(&'static str),
}

/// The rendered prompt: a system message and a user message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PromptText {
    /// The system message.
    pub system: String,
    /// The user message (sent together with the prompt image).
    pub user: String,
}

/// A material-agent prompt template: a `# system` section and a `# user`
/// section (each heading on a line of its own), using the placeholders
/// `[object_name]` (the item's object name) and `[categories]` (the
/// comma-separated category list).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PromptTemplate {
    system: String,
    user: String,
}

impl Default for PromptTemplate {
    fn default() -> Self {
        // The shipped template is checked by a test; parsing it cannot fail.
        Self::parse(DEFAULT_TEMPLATE).unwrap_or_else(|_| Self {
            system: String::new(),
            user: DEFAULT_TEMPLATE.to_string(),
        })
    }
}

impl PromptTemplate {
    /// Splits and checks a template's text.
    pub fn parse(text: &str) -> Result<Self, TemplateError> {
        let lines: Vec<&str> = text.lines().collect();
        let find = |heading: &'static str| {
            lines
                .iter()
                .position(|l| l.trim_end() == heading)
                .ok_or(TemplateError::MissingSection(heading))
        };
        let (s, u) = (find("# system")?, find("# user")?);
        let section = |from: usize, to: usize| lines[from + 1..to].join("\n").trim().to_string();
        let (system, user) = if s < u {
            (section(s, u), section(u, lines.len()))
        } else {
            (section(s, lines.len()), section(u, s))
        };
        for placeholder in ["[object_name]", "[categories]"] {
            if !system.contains(placeholder) && !user.contains(placeholder) {
                return Err(TemplateError::MissingPlaceholder(placeholder));
            }
        }
        Ok(Self { system, user })
    }

    /// The prompt for one item: the same text serves all its parts.
    pub fn render(&self, object_name: &str, categories: &Categories) -> PromptText {
        let list = categories.names().join(", ");
        let fill = |t: &str| {
            t.replace("[object_name]", object_name.trim())
                .replace("[categories]", &list)
        };
        PromptText {
            system: fill(&self.system),
            user: fill(&self.user),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::Planar;
    use std::path::PathBuf;

    fn golden(name: &str) -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("tests/golden")
            .join(name)
    }

    fn bless() -> bool {
        std::env::var_os("TEXPRO_BLESS").is_some_and(|v| v == "1")
    }

    /// A seeded stand-in for a reference image: a shaded "seat" on a gradient wall.
    fn reference() -> (RgbImage, Mask) {
        let img = Planar::from_fn(3, 96, 64, |c, x, y| {
            let (u, v) = (x as f32 / 96.0, y as f32 / 64.0);
            let seat = ((u - 0.5) / 0.3).powi(2) + ((v - 0.55) / 0.2).powi(2) <= 1.0;
            if seat {
                [0.55, 0.35, 0.2][c] * (0.8 + 0.2 * (x as f32 * 0.7).sin())
            } else {
                0.85 - 0.3 * v + 0.05 * c as f32
            }
        });
        let mask = Mask::from_fn(96, 64, |x, y| {
            let (u, v) = (x as f32 / 96.0, y as f32 / 64.0);
            let seat = ((u - 0.5) / 0.3).powi(2) + ((v - 0.55) / 0.2).powi(2) <= 1.0;
            image::Luma([if seat { 255 } else { 0 }])
        });
        (img.to_rgb(), mask)
    }

    #[test]
    fn prompt_image_matches_golden() {
        let (reference, mask) = reference();
        let image = prompt_image(&reference, &mask, DEFAULT_MARK_ALPHA).unwrap();
        assert_eq!(image.dimensions(), (192, 64));
        // The right half is the untouched reference; the left differs only under the mask.
        for (x, y, p) in reference.enumerate_pixels() {
            assert_eq!(image.get_pixel(x + 96, y), p);
            let marked = crate::imaging::is_set(&mask, x, y);
            assert_eq!(image.get_pixel(x, y) != p, marked && p.0 != MARK_COLOR);
        }
        let path = golden("agent_prompt_image.png");
        if bless() {
            image.save(&path).unwrap();
        }
        let expected = image::open(&path)
            .expect("golden image missing: run with TEXPRO_BLESS=1")
            .to_rgb8();
        assert_eq!(expected.dimensions(), image.dimensions());
        let worst = expected
            .as_raw()
            .iter()
            .zip(image.as_raw())
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap_or(0);
        assert!(
            worst <= 1,
            "prompt image differs from the golden by {worst}"
        );
    }

    #[test]
    fn rendered_text_matches_golden() {
        let text = PromptTemplate::default().render("armchair", &Categories::default());
        let rendered = format!("# system\n\n{}\n\n# user\n\n{}\n", text.system, text.user);
        assert!(!rendered.contains("[object_name]") && !rendered.contains("[categories]"));
        assert!(rendered.contains("part of the armchair is"));
        assert!(
            rendered.contains("asphalt, bricks, ceramic,") && rendered.contains("tiles, wood.")
        );
        let path = golden("material_agent_prompt.txt");
        if bless() {
            std::fs::write(&path, &rendered).unwrap();
        }
        let expected =
            std::fs::read_to_string(&path).expect("golden text missing: run with TEXPRO_BLESS=1");
        assert_eq!(rendered, expected);
    }

    #[test]
    fn templates_without_sections_or_placeholders_are_refused() {
        assert_eq!(
            PromptTemplate::parse("# user\nabout [object_name] in [categories]"),
            Err(TemplateError::MissingSection("# system"))
        );
        assert_eq!(
            PromptTemplate::parse("# system\nhi\n# user\nabout [categories]"),
            Err(TemplateError::MissingPlaceholder("[object_name]"))
        );
        assert!(PromptTemplate::parse(DEFAULT_TEMPLATE).is_ok());
    }
}
