//! The material agent (section 3.4, appendix "Material Agent Prompt Design"):
//! the prompt image (the part mask blended onto the reference, next to the
//! unmarked reference), the prompt text rendered from `prompts/material_agent.md`,
//! a tolerant parser of the multimodal model's replies, and the fallback used
//! when no usable reply comes back (the paper's ablation baseline: a vote among
//! the lowest-loss library materials).
//!
//! The conversation logic ([`classify`]) takes the chat as a closure; the
//! `agent.classify` stage plugs in the services layer's chat adapter.

mod categories;
mod classify;
mod fallback;
mod prompt;
mod reply;

pub use categories::{Categories, DEFAULT_CATEGORIES};
pub use classify::{Classification, DEFAULT_RETRIES, Role, Source, Turn, classify};
pub use fallback::{FALLBACK_VOTERS, vote_categories};
pub use prompt::{
    DEFAULT_MARK_ALPHA, DEFAULT_TEMPLATE, MARK_COLOR, PromptTemplate, PromptText, TemplateError,
    prompt_image,
};
pub use reply::{ParseMethod, ParsedReply, ReplyError, corrective_message, parse_reply};
