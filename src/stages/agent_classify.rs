//! The `agent.classify` stage: the material agent of section 3.4 asked, per
//! part, which library categories the marked part is made of, most likely
//! first. The prompt image, template, reply parser and retry/fallback logic
//! are [`crate::agent`]; this stage wires them to the `agent` service.
//!
//! Inputs: `masks` (`masks.align`'s masks and index), `references` (the
//! reference of each selected view, found as in `materials.match`), and,
//! optionally, `exemplars` (the rendered library, for the fallback vote) and
//! `truth` (the synthetic ground truth, which only the `mock` agent's `oracle`
//! mode reads; real references' `null` is ignored otherwise). The item's object name comes from its `object` field (see
//! `object_field`), else from its id.
//!
//! The service is `openai-chat` (one conversation per part: the rendered
//! prompt with the prompt image, a structured-output schema restricting the
//! categories, one corrective retry) or `mock` (`oracle`: the ground-truth
//! category first, then the heuristic order; `heuristic`: ranked from image
//! statistics). The mock's answer goes through the same reply parser. When no
//! usable answer comes back, the fallback is the paper's ablation baseline: a
//! vote among the 10 lowest-loss library materials under eq. 1 with alpha = 1
//! (needs `exemplars`; without them, the heuristic ranking).
//!
//! Outputs: `answers` (json) `{"object", "backend", "parts": [{"name",
//! "categories", "source", "agent_part", "replies", "method", "dropped",
//! "problems"}]}`, `source` being `agent`, `fallback` or `unseen` (a part no
//! view shows: no question is asked and `categories` is empty), and `prompts`
//! (images): the prompt image per part (`part_KKK.png`) and the prompt text
//! (`prompt.txt`).

use std::path::Path;

use rayon::prelude::*;
use serde::Serialize;
use serde_json::json;

use super::masks_align::{AlignedPart, MasksIndex};
use super::materials_match::{read_mask, read_reference, shared_exemplars, shared_extractor};
use crate::agent::{self, Categories, Classification, PromptTemplate, Role, Source, Turn};
use crate::features::FeatureSpec;
use crate::features::matching::{self, MatchParams};
use crate::services::config::MockMode;
use crate::services::mock_agent::{ImageStats, rank_heuristic, rank_oracle};
use crate::services::openai_chat::{
    ChatMessage, ChatRequest, Part, ResponseSchema, Role as ChatRole,
};
use crate::services::{BackendConfig, ServiceConfig};
use crate::stage::{ArtifactType, Port, ServiceHandle, StageContext, StageError, StageKind, Usage};
use crate::util::derive_seed;

/// The `agent.classify` stage kind.
pub struct AgentClassify;

crate::stage_params! {
    /// Params of `agent.classify`.
    pub struct AgentClassifyParams {
        /// The categories the agent may answer, in the order the prompt lists them (the library's 19 by default).
        pub categories: Vec<String> = agent::DEFAULT_CATEGORIES.iter().map(|c| c.to_string()).collect(),
        /// The item field holding the object's name (`[object_name]` in the prompt).
        pub object_field: String = "object".to_string(),
        /// Corrective retries after an unusable reply, before the fallback.
        pub retries: usize = agent::DEFAULT_RETRIES,
        /// Opacity of the red overlay that marks the part in the prompt image.
        pub mark_alpha: f32 = agent::DEFAULT_MARK_ALPHA,
        /// Materials voting in the fallback (section 4.4: the 10 lowest losses).
        pub fallback_voters: usize = agent::FALLBACK_VOTERS,
        /// Feature extractor of the fallback's matching (see `materials.match`).
        pub features: FeatureSpec = FeatureSpec::default(),
    }
}

#[derive(Debug, Serialize)]
struct PartAnswer {
    name: String,
    categories: Vec<String>,
    source: &'static str,
    agent_part: Option<String>,
    replies: Vec<String>,
    method: Option<agent::ParseMethod>,
    dropped: Vec<String>,
    problems: Vec<String>,
}

/// How the stage talks to its service.
enum Backend {
    Chat(Box<crate::services::OpenAiChat>),
    /// The mode and how many categories the answer names (0: all).
    Mock(MockMode, usize),
}

fn backend(handle: Option<&ServiceHandle>) -> Result<(Backend, String), StageError> {
    let handle =
        handle.ok_or_else(|| StageError::internal("`agent.classify` needs its `agent` service"))?;
    let config = match &handle.parsed {
        Some(c) => c.clone(),
        None => ServiceConfig::from_json(&handle.name, &handle.config, Path::new("."))
            .map_err(|e| StageError::input(e.to_string()))?,
    };
    let protocol = config.protocol().to_string();
    match &config.backend {
        BackendConfig::Mock(m) => Ok((Backend::Mock(m.mode, m.answer_len), protocol)),
        BackendConfig::OpenaiChat(_) => Ok((
            Backend::Chat(Box::new(
                crate::services::connect_chat(&config).map_err(service_error)?,
            )),
            protocol,
        )),
        _ => Err(StageError::input(format!(
            "service `{}` has protocol `{protocol}`, but `agent.classify` needs `openai-chat` or `mock`",
            handle.name
        ))),
    }
}

fn service_error(e: impl std::fmt::Display) -> StageError {
    StageError::new(crate::stage::ErrorClass::Service, e.to_string())
}

/// The structured-output schema: a part name and categories from the list.
fn schema(categories: &Categories) -> ResponseSchema {
    ResponseSchema {
        name: "material_categories".into(),
        schema: json!({
            "type": "object",
            "properties": {
                "part": {"type": "string"},
                "categories": {"type": "array", "items": {"type": "string", "enum": categories.names()}},
            },
            "required": ["part", "categories"],
            "additionalProperties": false,
        }),
    }
}

fn chat_messages(turns: &[Turn], image: &[u8]) -> Vec<ChatMessage> {
    turns
        .iter()
        .map(|t| {
            let mut parts = vec![Part::Text(t.text.clone())];
            if t.with_image {
                parts.push(Part::Png(image.to_vec()));
            }
            let role = match t.role {
                Role::System => ChatRole::System,
                Role::User => ChatRole::User,
                Role::Assistant => ChatRole::Assistant,
            };
            ChatMessage { role, parts }
        })
        .collect()
}

/// The ground-truth category of each part, which only the `mock` agent's
/// `oracle` mode reads. Real references have no ground truth (`references.truth`
/// is `null`), so asking for it there is the caller's error, named as such.
fn truth_categories(path: Option<&Path>, item: &str) -> Result<Vec<(String, String)>, StageError> {
    let missing = |why: &str| {
        StageError::input(format!(
            "item `{item}`: the mock agent's `oracle` mode needs the synthetic ground truth, but {why}; use a `synthetic` diffusion service, or the mock's `heuristic` mode or a real agent"
        ))
    };
    let Some(path) = path else {
        return Err(missing(
            "input `truth` is not wired (wire `truth = \"references.truth\"`)",
        ));
    };
    let truth = super::references_generate::read_truth(path)?.ok_or_else(|| {
        missing("`truth` is `null`: the references came from a real diffusion service")
    })?;
    Ok(truth
        .parts
        .into_iter()
        .map(|p| (p.part, p.category))
        .collect())
}

impl StageKind for AgentClassify {
    type Params = AgentClassifyParams;

    const KIND: &'static str = "agent.classify";
    /// Bump with every change of `prompts/material_agent.md` (a test pins its
    /// digest) or of the fallback's matching (4: sRGB decoding).
    const VERSION: u32 = 5;
    const DOC: &'static str = "Asks the material agent (a multimodal LLM, or the offline mock) which material categories each part is made of, most likely first (section 3.4): the part's aligned mask blended onto the reference beside the unmarked reference, the prompt of `prompts/material_agent.md`, a tolerant reply parser with one corrective retry, and the paper's fallback (a vote among the 10 lowest-loss library materials).";
    const SERVICE: Option<&'static str> = Some("agent");

    fn inputs(_params: &AgentClassifyParams) -> Option<Vec<Port>> {
        Some(vec![
            Port::new(
                "masks",
                ArtifactType::Images,
                "masks.align's aligned masks and index",
            ),
            Port::new(
                "references",
                ArtifactType::Images,
                "the reference image of each selected view",
            ),
            Port::new(
                "exemplars",
                ArtifactType::Images,
                "the rendered library, for the fallback vote",
            )
            .optional(),
            Port::new(
                "truth",
                ArtifactType::Json,
                "synthetic ground truth, for the mock agent's oracle mode",
            )
            .optional(),
        ])
    }

    fn outputs(_params: &AgentClassifyParams) -> Vec<Port> {
        vec![
            Port::new(
                "answers",
                ArtifactType::Json,
                "ranked categories per part, with the raw replies",
            ),
            Port::new(
                "prompts",
                ArtifactType::Images,
                "the prompt image per part and the prompt text",
            ),
        ]
    }

    fn item_fields(params: &AgentClassifyParams) -> Vec<String> {
        vec![params.object_field.clone()]
    }

    fn validate(
        params: &AgentClassifyParams,
        wiring: &crate::stage::Wiring<'_>,
    ) -> Result<(), String> {
        if Categories::new(&params.categories).names().is_empty() {
            return Err("`categories` must name at least one category".into());
        }
        if !wiring.has_service {
            return Err(
                "`agent.classify` needs `service = \"agent\"` (an `openai-chat` or `mock` service)"
                    .into(),
            );
        }
        Ok(())
    }

    fn run(params: &AgentClassifyParams, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let masks_dir = ctx.input("masks")?.to_path_buf();
        let index = MasksIndex::read(&masks_dir)?;
        let refs = ctx.input("references")?.to_path_buf();
        let exemplars = ctx
            .input_opt("exemplars")
            .map(shared_exemplars)
            .transpose()?;
        let (backend, protocol) = backend(ctx.service)?;
        // Only the oracle reads the truth: with real references it is `null`.
        let truth = match backend {
            Backend::Mock(MockMode::Oracle, _) => {
                truth_categories(ctx.input_opt("truth"), ctx.item_id())?
            }
            _ => Vec::new(),
        };
        let categories = Categories::new(&params.categories);
        let object = ctx
            .item
            .and_then(|i| i.field_text(&params.object_field))
            .unwrap_or_else(|| ctx.item_id().to_string());
        let prompt = PromptTemplate::default().render(&object, &categories);
        let prompts_dir = ctx.output("prompts")?;
        std::fs::write(
            prompts_dir.join("prompt.txt"),
            format!("{}\n\n{}\n", prompt.system, prompt.user),
        )
        .map_err(|e| StageError::io(format!("cannot write the prompt text: {e}")))?;
        let seed = derive_seed(&[&ctx.seed.to_le_bytes(), ctx.item_id().as_bytes()]);
        let service = ctx.service;
        let asked: Vec<(PartAnswer, Usage)> = index
            .parts
            .par_iter()
            .map(|part| {
                let job = Job {
                    part,
                    masks_dir: &masks_dir,
                    refs: &refs,
                    prompts_dir: &prompts_dir,
                };
                job.run(
                    params,
                    &categories,
                    &prompt,
                    &backend,
                    &truth,
                    exemplars.as_ref().map(|e| e.as_slice()),
                    service,
                    seed,
                )
            })
            .collect::<Result<_, _>>()?;
        let fallbacks = asked.iter().filter(|(a, _)| a.source == "fallback").count();
        let mut parts = Vec::with_capacity(asked.len());
        for (answer, usage) in asked {
            ctx.usage.add(&usage);
            parts.push(answer);
        }
        ctx.note("backend", protocol.clone());
        ctx.note("fallbacks", fallbacks);
        let doc = json!({ "object": object, "backend": protocol, "parts": parts });
        let out = ctx.output("answers")?;
        let text =
            serde_json::to_vec_pretty(&doc).map_err(|e| StageError::internal(e.to_string()))?;
        std::fs::write(&out, text)
            .map_err(|e| StageError::io(format!("cannot write `{}`: {e}", out.display())))
    }
}

/// One part's question.
struct Job<'a> {
    part: &'a AlignedPart,
    masks_dir: &'a Path,
    refs: &'a Path,
    prompts_dir: &'a Path,
}

impl Job<'_> {
    #[allow(clippy::too_many_arguments)]
    fn run(
        &self,
        params: &AgentClassifyParams,
        categories: &Categories,
        prompt: &agent::PromptText,
        backend: &Backend,
        truth: &[(String, String)],
        exemplars: Option<&[matching::Exemplar]>,
        service: Option<&ServiceHandle>,
        seed: u64,
    ) -> Result<(PartAnswer, Usage), StageError> {
        let part = self.part;
        let mut usage = Usage::default();
        let (Some(view), Some(file)) = (part.view, part.seen_file()) else {
            return Ok((answer(&part.name, None, "unseen"), usage));
        };
        let reference = read_reference(self.refs, view)?;
        let mask = read_mask(self.masks_dir, file)?;
        let image = agent::prompt_image(&reference, &mask, params.mark_alpha)
            .map_err(|e| StageError::input(format!("part `{}`: {e}", part.name)))?;
        // Named after M_ij's file, whichever mask it shows.
        let name = part.file.as_ref().unwrap_or(file);
        image.save(self.prompts_dir.join(name)).map_err(|e| {
            StageError::io(format!(
                "cannot write the prompt image of `{}`: {e}",
                part.name
            ))
        })?;
        let png = crate::services::codec::rgb_png(&image);
        let heuristic = || {
            rank_heuristic(
                ImageStats::of(&reference, &mask).as_ref(),
                categories.names(),
            )
        };
        let fallback = || -> Vec<String> {
            match exemplars {
                Some(lib) => vote(&reference, &mask, lib, params, seed, &part.name)
                    .unwrap_or_else(|_| heuristic()),
                None => heuristic(),
            }
        };
        let part_seed = derive_seed(&[&seed.to_le_bytes(), part.name.as_bytes()]);
        let result: Classification = match backend {
            Backend::Chat(chat) => agent::classify(
                prompt,
                categories,
                params.retries,
                |turns| {
                    let _permit = service.map(ServiceHandle::acquire);
                    let request = ChatRequest {
                        messages: chat_messages(turns, &png),
                        schema: Some(schema(categories)),
                        seed: Some(part_seed),
                    };
                    let response = chat.chat(&request).map_err(|e| e.to_string())?;
                    usage.add(&response.usage);
                    Ok(response.content)
                },
                fallback,
            ),
            Backend::Mock(mode, answer_len) => {
                let mut ranked = match mode {
                    MockMode::Heuristic => heuristic(),
                    MockMode::Oracle => {
                        let t = truth
                            .iter()
                            .find(|(p, _)| *p == part.name)
                            .map(|(_, c)| c.as_str());
                        match t {
                            Some(t) => rank_oracle(t, &heuristic()),
                            None => heuristic(),
                        }
                    }
                };
                if *answer_len > 0 {
                    ranked.truncate(*answer_len);
                }
                let reply = json!({"part": part.name, "categories": ranked}).to_string();
                agent::classify(
                    prompt,
                    categories,
                    params.retries,
                    |_| Ok(reply.clone()),
                    fallback,
                )
            }
        };
        let source = match result.source {
            Source::Agent => "agent",
            Source::Fallback => "fallback",
        };
        let mut out = answer(&part.name, Some(result.categories.clone()), source);
        out.agent_part = result.agent_part;
        out.replies = result.replies;
        out.method = result.method;
        out.dropped = result.dropped;
        out.problems = result.problems;
        Ok((out, usage))
    }
}

fn answer(name: &str, categories: Option<Vec<String>>, source: &'static str) -> PartAnswer {
    PartAnswer {
        name: name.to_string(),
        categories: categories.unwrap_or_default(),
        source,
        agent_part: None,
        replies: Vec::new(),
        method: None,
        dropped: Vec::new(),
        problems: Vec::new(),
    }
}

/// The fallback: eq. 1 with alpha = 1 over the whole library, then the vote.
fn vote(
    reference: &image::RgbImage,
    mask: &crate::imaging::Mask,
    library: &[matching::Exemplar],
    params: &AgentClassifyParams,
    seed: u64,
    part: &str,
) -> Result<Vec<String>, StageError> {
    let extractor = shared_extractor(&params.features)?;
    let mp = MatchParams {
        alpha: 1.0,
        ..MatchParams::default()
    };
    let fail = |e: matching::MatchError| StageError::input(format!("part `{part}`: {e}"));
    let query = matching::prepare_query(reference, mask, extractor.as_ref(), &mp).map_err(fail)?;
    let mut all: Vec<String> = Vec::new();
    for e in library {
        if !all.contains(&e.category) {
            all.push(e.category.clone());
        }
    }
    let s = derive_seed(&[&seed.to_le_bytes(), part.as_bytes(), b"fallback"]);
    let result =
        matching::match_part(&query, library, &all, extractor.as_ref(), &mp, s).map_err(fail)?;
    let triples: Vec<(&str, &str, f64)> = result
        .candidates
        .iter()
        .map(|c| (c.material.as_str(), c.category.as_str(), c.raw_loss))
        .collect();
    Ok(agent::vote_categories(&triples, params.fallback_voters))
}

#[cfg(test)]
mod tests {
    use super::super::masks_align::tests::{run_stage, write_fixture};
    use super::super::masks_align::{MasksAlign, MasksAlignParams};
    use super::super::materials_match::tests::{write_exemplars, write_references};
    use super::*;
    use crate::services::loopback::fake_openai;
    use crate::stage::Item;
    use std::path::PathBuf;

    struct Fixture {
        _dir: tempfile::TempDir,
        masks: PathBuf,
        refs: PathBuf,
        exemplars: PathBuf,
        truth: PathBuf,
        staging: PathBuf,
    }

    fn fixture() -> Fixture {
        let dir = tempfile::tempdir().unwrap();
        let (sel, views, seg) = write_fixture(dir.path());
        let align = dir.path().join("align");
        std::fs::create_dir_all(&align).unwrap();
        run_stage::<MasksAlign>(
            &MasksAlignParams::default(),
            &[("selection", &sel), ("views", &views), ("segment", &seg)],
            &align,
            None,
            None,
        )
        .unwrap();
        let (exemplars, refs) = (dir.path().join("exemplars"), dir.path().join("refs"));
        write_exemplars(&exemplars);
        write_references(&refs);
        let truth = dir.path().join("truth.json");
        std::fs::write(
            &truth,
            r#"{"backend": "synthetic", "views": [], "parts": [{"part": "seat", "material": "red_stripes", "category": "fabric", "params": {}}, {"part": "back", "material": "white_tiles", "category": "tiles", "params": {}}]}"#,
        )
        .unwrap();
        let staging = dir.path().join("staging");
        std::fs::create_dir_all(&staging).unwrap();
        Fixture {
            masks: align.join("masks"),
            refs,
            exemplars,
            truth,
            staging,
            _dir: dir,
        }
    }

    fn item() -> Item {
        let mut fields = serde_json::Map::new();
        fields.insert("object".into(), json!("armchair"));
        Item {
            id: "chair-1".into(),
            fields,
            root: PathBuf::from("/data"),
            allow_outside_root: false,
        }
    }

    fn run(f: &Fixture, service: serde_json::Value, with_exemplars: bool) -> serde_json::Value {
        try_run(f, service, with_exemplars, Some(&f.truth)).unwrap()
    }

    fn try_run(
        f: &Fixture,
        service: serde_json::Value,
        with_exemplars: bool,
        truth: Option<&Path>,
    ) -> Result<serde_json::Value, StageError> {
        let handle = ServiceHandle::new("agent", service);
        let mut inputs: Vec<(&str, &Path)> = vec![("masks", &f.masks), ("references", &f.refs)];
        if let Some(truth) = truth {
            inputs.push(("truth", truth));
        }
        if with_exemplars {
            inputs.push(("exemplars", &f.exemplars));
        }
        let item = item();
        let params = AgentClassifyParams {
            categories: vec![
                "fabric".into(),
                "tiles".into(),
                "metal".into(),
                "wood".into(),
            ],
            ..Default::default()
        };
        run_stage::<AgentClassify>(&params, &inputs, &f.staging, Some(&item), Some(&handle))?;
        Ok(serde_json::from_slice(&std::fs::read(f.staging.join("answers")).unwrap()).unwrap())
    }

    /// The digest of `prompts/material_agent.md` that `AgentClassify::VERSION`
    /// was set for: the template is not a param, so changing it must bump the
    /// version, or cached answers would outlive their prompt.
    const TEMPLATE_SHA256: &str =
        "a318c5877ff61c8abdfcc35aa12ca75d8ceeb0512bf7151e8f568051273c528a";

    #[test]
    fn the_version_was_bumped_for_this_template() {
        assert_eq!(
            crate::util::sha256_hex(agent::DEFAULT_TEMPLATE.as_bytes()),
            TEMPLATE_SHA256,
            "prompts/material_agent.md changed: bump `AgentClassify::VERSION` and update `TEMPLATE_SHA256`"
        );
    }

    #[test]
    fn mock_oracle_puts_the_truth_first_and_unseen_parts_are_marked() {
        let f = fixture();
        let out = run(&f, json!({"protocol": "mock", "mode": "oracle"}), false);
        let parts = out["parts"].as_array().unwrap();
        assert_eq!(out["object"], "armchair");
        assert_eq!(parts[0]["categories"][0], "fabric");
        assert_eq!(parts[1]["categories"][0], "tiles");
        assert_eq!(parts[0]["source"], "agent");
        // A few plausible categories by default, as a real agent answers.
        assert_eq!(parts[0]["categories"].as_array().unwrap().len(), 3);
        assert_eq!(parts[3]["source"], "unseen");
        let all = run(
            &f,
            json!({"protocol": "mock", "mode": "oracle", "answer_len": 0}),
            false,
        );
        assert_eq!(all["parts"][0]["categories"].as_array().unwrap().len(), 4);
        assert_eq!(all["parts"][0]["categories"][0], "fabric");
        let text = std::fs::read_to_string(f.staging.join("prompts/prompt.txt")).unwrap();
        assert!(text.contains("armchair") && text.contains("fabric, tiles, metal, wood"));
        let img = image::open(f.staging.join("prompts/part_000.png")).unwrap();
        assert_eq!((img.width(), img.height()), (128, 48));
    }

    #[test]
    fn openai_chat_replies_are_parsed_and_nonsense_falls_back_to_the_vote() {
        let f = fixture();
        let server = fake_openai(
            "```json\n{\"part\": \"seat\", \"categories\": [\"Cloth\", \"glass\"]}\n```",
        );
        let service = json!({"protocol": "openai-chat", "url": format!("{}/v1", server.url()), "model": "m", "max_retries": 0});
        let out = run(&f, service, false);
        let seat = &out["parts"][0];
        assert_eq!(seat["categories"], json!(["fabric"]));
        assert_eq!(seat["dropped"], json!(["glass"]));
        assert_eq!(seat["method"], "json");
        let request = server.requests_to("/v1/chat/completions")[0].json();
        assert_eq!(request["response_format"]["type"], "json_schema");
        assert!(
            request["messages"][1]["content"][1]["image_url"]["url"]
                .as_str()
                .unwrap()
                .starts_with("data:image/png;base64,")
        );

        let f = fixture();
        let server = fake_openai("Sorry, I cannot see the image.");
        let service = json!({"protocol": "openai-chat", "url": format!("{}/v1", server.url()), "model": "m", "max_retries": 0});
        let out = run(&f, service, true);
        let seat = &out["parts"][0];
        assert_eq!(seat["source"], "fallback");
        assert_eq!(seat["replies"].as_array().unwrap().len(), 2);
        // Three visible parts, each asked twice.
        assert_eq!(server.requests_to("/v1/chat/completions").len(), 6);
        assert_eq!(seat["categories"][0], "fabric", "{seat:#}");
    }

    /// Real references have no ground truth: `references.truth` is `null`.
    /// Only the oracle needs one; every other backend ignores it.
    #[test]
    fn a_null_truth_is_ignored_unless_the_oracle_needs_it() {
        let f = fixture();
        let null = f.staging.parent().unwrap().join("null_truth.json");
        std::fs::write(&null, "null").unwrap();
        let server = fake_openai("{\"part\": \"seat\", \"categories\": [\"fabric\"]}");
        let chat = json!({"protocol": "openai-chat", "url": format!("{}/v1", server.url()), "model": "m", "max_retries": 0});
        let out = try_run(&f, chat, false, Some(&null)).unwrap();
        assert_eq!(out["parts"][0]["categories"], json!(["fabric"]), "{out:#}");
        let heuristic = json!({"protocol": "mock", "mode": "heuristic"});
        let out = try_run(&f, heuristic, false, Some(&null)).unwrap();
        assert_eq!(out["parts"][0]["source"], "agent", "{out:#}");

        let oracle = json!({"protocol": "mock", "mode": "oracle"});
        let err = try_run(&f, oracle.clone(), false, Some(&null)).unwrap_err();
        assert!(
            err.message.contains("item `chair-1`")
                && err
                    .message
                    .contains("`oracle` mode needs the synthetic ground truth")
                && err.message.contains("real diffusion service"),
            "{}",
            err.message
        );
        let err = try_run(&f, oracle, false, None).unwrap_err();
        assert!(err.message.contains("not wired"), "{}", err.message);
    }
}
