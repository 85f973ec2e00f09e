//! The engine table of the Rust core: every model family this crate runs and decodes, one
//! [`EngineInfo`] entry each.
//!
//! An entry holds what the core needs to run a model: the manifest's name of the engine (what
//! Python passes to `OnnxDetector`), the other names it accepts, the output format it decodes,
//! and its default preprocessing. The decoding itself is the engine's pair of functions in
//! [`crate::decode`] and its graph check and run in [`crate::session`]. Python's engine table
//! (`openral.engines`) holds what only Python uses (manifest rules, tiers, default rates,
//! wording); the binding exposes [`ENGINES`] (`openral._native.onnx_engines()`), and the tests
//! check that Python's native entries are exactly these.
//!
//! ```
//! use detect::Engine;
//! assert_eq!(Engine::parse("D-FINE"), Some(Engine::RtDetr));
//! assert_eq!(Engine::NanoDet.output_format(), "nanodet_dfl");
//! assert_eq!(Engine::expected(), "nanodet_onnx or rtdetr_onnx");
//! ```

use crate::preprocess::PreprocessConfig;

/// Which output format (and decoder) a model has. The discriminant is the engine's index in
/// [`ENGINES`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(usize)]
pub enum Engine {
    /// NanoDet: one image input, per-stride sigmoid scores + DFL box regression, NMS.
    NanoDet = 0,
    /// RT-DETR / D-FINE deploy format: `images` + `orig_target_sizes` in,
    /// `labels`/`boxes`/`scores` out, no NMS.
    RtDetr = 1,
}

/// One engine of the table.
#[derive(Clone, Copy, Debug)]
pub struct EngineInfo {
    /// The engine.
    pub engine: Engine,
    /// Its name in a manifest's `detector.engine`.
    pub name: &'static str,
    /// Other names [`Engine::parse`] accepts (lowercase).
    pub aliases: &'static [&'static str],
    /// The manifest's `detector.output_format` it decodes.
    pub output_format: &'static str,
    /// Its default preprocessing (the bundled or official model's input).
    pub default_preprocess: fn() -> PreprocessConfig,
}

/// Every engine the core runs, in the order Python's table lists them.
pub const ENGINES: [EngineInfo; 2] = [
    EngineInfo {
        engine: Engine::NanoDet,
        name: "nanodet_onnx",
        aliases: &["nanodet"],
        output_format: "nanodet_dfl",
        default_preprocess: PreprocessConfig::nanodet_416,
    },
    EngineInfo {
        engine: Engine::RtDetr,
        name: "rtdetr_onnx",
        aliases: &["rtdetr", "rt-detr", "dfine", "d-fine"],
        output_format: "rtdetr_deploy",
        default_preprocess: PreprocessConfig::rtdetr_640,
    },
];

impl Engine {
    /// Parses an engine's name or one of its aliases (case-insensitive; the manifest's
    /// `engine` names are accepted as is).
    pub fn parse(name: &str) -> Option<Engine> {
        let name = name.to_ascii_lowercase();
        ENGINES
            .iter()
            .find(|e| e.name == name || e.aliases.contains(&name.as_str()))
            .map(|e| e.engine)
    }

    /// The engine's entry in [`ENGINES`].
    pub fn info(self) -> &'static EngineInfo {
        // In bounds: every variant's discriminant is its entry's index (tested below).
        &ENGINES[self as usize]
    }

    /// The manifest's name of the engine (`nanodet_onnx`, `rtdetr_onnx`): what
    /// [`Engine::parse`] reads back.
    pub fn as_str(self) -> &'static str {
        self.info().name
    }

    /// The output format it decodes (`nanodet_dfl`, `rtdetr_deploy`).
    pub fn output_format(self) -> &'static str {
        self.info().output_format
    }

    /// Its default preprocessing.
    pub fn default_preprocess(self) -> PreprocessConfig {
        (self.info().default_preprocess)()
    }

    /// The engines' names for a message: `nanodet_onnx or rtdetr_onnx`.
    pub fn expected() -> String {
        ENGINES
            .iter()
            .map(|e| e.name)
            .collect::<Vec<_>>()
            .join(" or ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_engine_has_one_entry_and_its_names_parse_back() {
        for engine in [Engine::NanoDet, Engine::RtDetr] {
            assert_eq!(ENGINES.iter().filter(|e| e.engine == engine).count(), 1);
            assert_eq!(ENGINES[engine as usize].engine, engine);
            assert_eq!(engine.info().engine, engine);
            assert_eq!(Engine::parse(engine.as_str()), Some(engine));
            for alias in engine.info().aliases {
                assert_eq!(Engine::parse(&alias.to_ascii_uppercase()), Some(engine));
            }
        }
        assert_eq!(Engine::parse("yolo"), None);
    }
}
