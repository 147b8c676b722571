//! The conversation with the agent for one part: ask, read the reply, ask once
//! more with a short corrective message if the reply is unusable, and fall back
//! to the matching-loss vote when that fails too. The chat itself is a closure,
//! so this works with any backend (and with scripted replies in tests).

use super::{Categories, ParseMethod, PromptText, corrective_message, parse_reply};
use serde::Serialize;

/// Corrective retries after an unusable reply before falling back (the
/// first question is not counted).
pub const DEFAULT_RETRIES: usize = 1;

/// Who speaks a turn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// The system message.
    System,
    /// Our side.
    User,
    /// The model.
    Assistant,
}

/// One message of the conversation.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Turn {
    /// Who speaks.
    pub role: Role,
    /// The text.
    pub text: String,
    /// Whether the prompt image goes with this message.
    pub with_image: bool,
}

/// Where a part's categories came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Source {
    /// The agent's reply.
    Agent,
    /// The vote among the lowest-loss materials.
    Fallback,
}

/// The outcome for one part.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Classification {
    /// Categories, most likely first.
    pub categories: Vec<String>,
    /// Where they came from.
    pub source: Source,
    /// The part as the agent named it.
    pub agent_part: Option<String>,
    /// Every raw reply, in order (kept in the entry for inspection).
    pub replies: Vec<String>,
    /// How the accepted reply was read.
    pub method: Option<ParseMethod>,
    /// Answers outside the category list.
    pub dropped: Vec<String>,
    /// Why replies were refused, or why the chat failed.
    pub problems: Vec<String>,
}

/// Runs the conversation. `ask` gets the whole conversation so far and returns
/// the model's reply (or an error text, e.g. a failed service call, which ends
/// the conversation and falls back); `fallback` gives the vote's categories.
pub fn classify(
    prompt: &PromptText,
    categories: &Categories,
    retries: usize,
    mut ask: impl FnMut(&[Turn]) -> Result<String, String>,
    fallback: impl FnOnce() -> Vec<String>,
) -> Classification {
    let mut turns = vec![
        Turn {
            role: Role::System,
            text: prompt.system.clone(),
            with_image: false,
        },
        Turn {
            role: Role::User,
            text: prompt.user.clone(),
            with_image: true,
        },
    ];
    let mut out = Classification {
        categories: Vec::new(),
        source: Source::Fallback,
        agent_part: None,
        replies: Vec::new(),
        method: None,
        dropped: Vec::new(),
        problems: Vec::new(),
    };
    for attempt in 0..=retries {
        let reply = match ask(&turns) {
            Ok(reply) => reply,
            Err(problem) => {
                out.problems.push(problem);
                break;
            }
        };
        out.replies.push(reply.clone());
        match parse_reply(&reply, categories) {
            Ok(parsed) => {
                out.categories = parsed.categories;
                out.source = Source::Agent;
                out.agent_part = parsed.part;
                out.method = Some(parsed.method);
                out.dropped = parsed.dropped;
                return out;
            }
            Err(problem) => {
                out.problems.push(problem.to_string());
                if attempt < retries {
                    turns.push(Turn {
                        role: Role::Assistant,
                        text: reply,
                        with_image: false,
                    });
                    turns.push(Turn {
                        role: Role::User,
                        text: corrective_message(categories),
                        with_image: false,
                    });
                }
            }
        }
    }
    out.categories = fallback();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn prompt() -> PromptText {
        PromptText {
            system: "sys".into(),
            user: "which materials?".into(),
        }
    }

    #[test]
    fn a_good_reply_is_taken_at_once() {
        let mut calls = 0;
        let c = classify(
            &prompt(),
            &Categories::default(),
            1,
            |turns| {
                calls += 1;
                assert_eq!(turns.len(), 2);
                assert!(turns[1].with_image && turns[0].role == Role::System);
                Ok(r#"{"part": "seat", "categories": ["Leather", "fabric"]}"#.into())
            },
            || panic!("no fallback expected"),
        );
        assert_eq!(calls, 1);
        assert_eq!(c.categories, ["leather", "fabric"]);
        assert_eq!(
            (c.source, c.agent_part.as_deref()),
            (Source::Agent, Some("seat"))
        );
    }

    #[test]
    fn an_unusable_reply_gets_one_corrective_retry() {
        let replies = ["", "```json\n{\"categories\": [\"wood\"]}\n```"];
        let mut seen = Vec::new();
        let c = classify(
            &prompt(),
            &Categories::default(),
            1,
            |turns| {
                seen.push(turns.to_vec());
                Ok(replies[seen.len() - 1].to_string())
            },
            Vec::new,
        );
        assert_eq!(c.categories, ["wood"]);
        assert_eq!(c.replies.len(), 2);
        let second = &seen[1];
        assert_eq!(second.len(), 4);
        assert_eq!(second[2].role, Role::Assistant);
        assert!(second[3].text.contains("could not be read") && !second[3].with_image);
        assert_eq!(c.problems, ["the agent's reply is empty"]);
    }

    #[test]
    fn persistent_nonsense_or_a_failed_call_falls_back() {
        let c = classify(
            &prompt(),
            &Categories::default(),
            1,
            |_| Ok("I like turtles".into()),
            || vec!["metal".into()],
        );
        assert_eq!(
            (c.categories.as_slice(), c.source),
            (&["metal".to_string()][..], Source::Fallback)
        );
        assert_eq!(c.replies.len(), 2);
        let c = classify(
            &prompt(),
            &Categories::default(),
            3,
            |_| Err("http 500".into()),
            || vec!["wood".into()],
        );
        assert_eq!(c.categories, ["wood"]);
        assert_eq!(c.problems, ["http 500"]);
        assert!(c.replies.is_empty());
    }
}
