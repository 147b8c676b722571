//! One module per stage kind, and the explicit registry of all of them.
//!
//! To add a kind: implement [`StageKind`](crate::stage::StageKind) in a module
//! here and add one line to [`registry`]. `texpro-flow stages` and the README's
//! stage table are generated from this list.

pub mod agent_classify;
pub mod command;
pub mod library_exemplars;
pub mod masks_align;
pub mod masks_segment;
pub mod materials_export;
pub mod materials_match;
pub mod materials_optimize;
pub mod mesh_load;
pub mod preview_relight;
pub mod references_generate;
pub mod views_select;

use std::sync::OnceLock;

use crate::stage::{Kind, Registry};

/// Every stage kind this build knows.
pub fn registry() -> &'static Registry {
    static REGISTRY: OnceLock<Registry> = OnceLock::new();
    REGISTRY.get_or_init(|| {
        Registry::new(vec![
            Box::new(Kind::<command::Command>::new()),
            Box::new(Kind::<mesh_load::MeshLoad>::new()),
            Box::new(Kind::<views_select::ViewsSelect>::new()),
            Box::new(Kind::<library_exemplars::LibraryExemplars>::new()),
            Box::new(Kind::<masks_align::MasksAlign>::new()),
            Box::new(Kind::<agent_classify::AgentClassify>::new()),
            Box::new(Kind::<materials_match::MaterialsMatch>::new()),
            Box::new(Kind::<materials_optimize::MaterialsOptimize>::new()),
            Box::new(Kind::<references_generate::ReferencesGenerate>::new()),
            Box::new(Kind::<masks_segment::MasksSegment>::new()),
            Box::new(Kind::<materials_export::MaterialsExport>::new()),
            Box::new(Kind::<preview_relight::PreviewRelight>::new()),
        ])
        .expect("stage kind names are unique")
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn registry_builds_and_documents_every_kind() {
        let registry = super::registry();
        assert!(registry.get("command").is_some());
        for kind in registry.kinds() {
            assert!(!kind.doc().is_empty(), "kind `{}` has no doc", kind.kind());
        }
    }
}
