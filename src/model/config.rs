//! `ModelConfig`: the JSON description of a network (VGGT sizes plus the DePT3R additions).
//!
//! ```json
//! {"img_size": 518, "patch_size": 14, "embed_dim": 1024, "num_register_tokens": 4,
//!  "patch_embed": {"depth": 24, "num_heads": 16, "mlp_ratio": 4.0},
//!  "aggregator": {"depth": 24, "num_heads": 16, "mlp_ratio": 4.0, "rope_freq": 100.0},
//!  "camera_head": {"trunk_depth": 4, "num_heads": 16, "mlp_ratio": 4.0, "iterations": 4},
//!  "dpt": {"features": 256, "out_channels": [256, 512, 1024, 1024],
//!          "intermediate_layer_idx": [4, 11, 17, 23]},
//!  "motion_head": true, "intrinsic_embed": true, "query_embed": true}
//! ```
//! `img_size` is the size the ViT position embedding was trained at (its grid is
//! `img_size / patch_size` square); inputs of any size that is a multiple of `patch_size` work.
//! The camera head and DPT heads read `2 * embed_dim` wide tokens (frame and global concat).

use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VitConfig {
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_ratio: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AggregatorConfig {
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_ratio: f64,
    #[serde(default = "default_rope_freq")]
    pub rope_freq: f64,
}

fn default_rope_freq() -> f64 {
    100.0
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraHeadConfig {
    pub trunk_depth: usize,
    pub num_heads: usize,
    pub mlp_ratio: f64,
    #[serde(default = "default_iterations")]
    pub iterations: usize,
}

fn default_iterations() -> usize {
    4
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DptConfig {
    pub features: usize,
    pub out_channels: [usize; 4],
    pub intermediate_layer_idx: [usize; 4],
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    pub img_size: usize,
    pub patch_size: usize,
    pub embed_dim: usize,
    pub num_register_tokens: usize,
    pub patch_embed: VitConfig,
    pub aggregator: AggregatorConfig,
    pub camera_head: CameraHeadConfig,
    pub dpt: DptConfig,
    /// DePT3R's motion head (a DPT head like the point head, predicting M_{t->q}).
    #[serde(default)]
    pub motion_head: bool,
    /// DePT3R's intrinsic embedding (Linear 3 -> E on (fx/W, fy/H, cy/H)).
    #[serde(default)]
    pub intrinsic_embed: bool,
    /// DePT3R's query-frame embedding (1, 1, E) added to the query frame's tokens.
    #[serde(default)]
    pub query_embed: bool,
    /// VGGT's track head (a feature-only DPT head and an iterative tracker); its presence
    /// enables the head.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub track_head: Option<TrackHeadConfig>,
}

/// VGGT's `TrackHead`: a DPT feature extractor (`feature_only`, `down_ratio` 2, no position
/// embedding) and `BaseTrackerPredictor`, refined `iters` times.
///
/// ```json
/// "track_head": {"features": 32, "out_channels": [16, 32, 64, 64], "intermediate_layer_idx": [0, 0, 1, 1],
///                "hidden_size": 64, "corr_levels": 7, "corr_radius": 4, "stride": 2, "iters": 4}
/// ```
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackHeadConfig {
    /// Channels of the feature maps (the tracker's latent width).
    pub features: usize,
    #[serde(default = "default_track_out_channels")]
    pub out_channels: [usize; 4],
    #[serde(default = "default_track_layer_idx")]
    pub intermediate_layer_idx: [usize; 4],
    pub hidden_size: usize,
    pub corr_levels: usize,
    pub corr_radius: usize,
    /// Feature-map pixels per image pixel: the tracker works on H/stride x W/stride maps.
    pub stride: usize,
    /// Refinement iterations.
    pub iters: usize,
    /// Update-former depth (time blocks; as many virtual-space blocks).
    #[serde(default = "default_track_depth")]
    pub depth: usize,
    #[serde(default = "default_track_heads")]
    pub num_heads: usize,
    #[serde(default = "default_virtual_tracks")]
    pub num_virtual_tracks: usize,
    #[serde(default = "default_track_mlp_ratio")]
    pub mlp_ratio: f64,
    /// Divisor of the flow features (the image size VGGT was trained at).
    #[serde(default = "default_track_max_scale")]
    pub max_scale: f64,
}

fn default_track_out_channels() -> [usize; 4] {
    [256, 512, 1024, 1024]
}
fn default_track_layer_idx() -> [usize; 4] {
    [4, 11, 17, 23]
}
fn default_track_depth() -> usize {
    6
}
fn default_track_heads() -> usize {
    8
}
fn default_virtual_tracks() -> usize {
    64
}
fn default_track_mlp_ratio() -> f64 {
    4.0
}
fn default_track_max_scale() -> f64 {
    518.0
}

impl TrackHeadConfig {
    /// VGGT-1B's track head as released.
    pub fn vggt_1b() -> Self {
        Self {
            features: 128,
            out_channels: default_track_out_channels(),
            intermediate_layer_idx: default_track_layer_idx(),
            hidden_size: 384,
            corr_levels: 7,
            corr_radius: 4,
            stride: 2,
            iters: 4,
            depth: default_track_depth(),
            num_heads: default_track_heads(),
            num_virtual_tracks: default_virtual_tracks(),
            mlp_ratio: default_track_mlp_ratio(),
            max_scale: default_track_max_scale(),
        }
    }

    /// The `vggt_track_a` fixture's head.
    pub fn tiny() -> Self {
        Self {
            features: 32,
            out_channels: [16, 32, 64, 64],
            intermediate_layer_idx: [0, 0, 1, 1],
            hidden_size: 64,
            ..Self::vggt_1b()
        }
    }

    /// Width of the update-former's input tokens: flow embedding (+4), correlation and track
    /// features.
    pub fn transformer_dim(&self) -> usize {
        3 * self.features + 4
    }

    /// Correlation taps per level.
    pub fn taps(&self) -> usize {
        (2 * self.corr_radius + 1).pow(2)
    }

    /// The smallest model-input height and width the correlation pyramid can be built on: the
    /// H/stride x W/stride map is halved `corr_levels - 1` times and each level needs a pixel.
    pub fn min_image_side(&self) -> usize {
        self.stride << (self.corr_levels - 1)
    }

    /// The feature-map side DPT produces for an image side of `side` pixels.
    pub fn feature_side(&self, side: usize, patch: usize) -> usize {
        (side / patch) * patch / 2
    }

    fn validate(&self, aggregator_depth: usize) -> anyhow::Result<()> {
        let count = |field: &str, min: usize, max: usize, v: usize| -> anyhow::Result<()> {
            if v < min || v > max {
                anyhow::bail!("model config track_head.{field}: {v} is out of range {min}..={max}");
            }
            Ok(())
        };
        count("features", 8, 4096, self.features)?;
        if !self.features.is_multiple_of(4) {
            anyhow::bail!(
                "model config track_head.features: {} must be a multiple of 4 (the flow embedding takes features/2 sin-cos pairs)",
                self.features
            );
        }
        for (i, &c) in self.out_channels.iter().enumerate() {
            count(&format!("out_channels[{i}]"), 1, 16384, c)?;
        }
        if let Some(&bad) = self
            .intermediate_layer_idx
            .iter()
            .find(|&&i| i >= aggregator_depth)
        {
            anyhow::bail!(
                "model config track_head.intermediate_layer_idx {bad} is out of range for aggregator depth {aggregator_depth}"
            );
        }
        count("hidden_size", 1, 16384, self.hidden_size)?;
        count("num_heads", 1, 1024, self.num_heads)?;
        if !self.hidden_size.is_multiple_of(self.num_heads) {
            anyhow::bail!(
                "model config track_head.hidden_size {} is not divisible by num_heads {}",
                self.hidden_size,
                self.num_heads
            );
        }
        count("corr_levels", 1, 16, self.corr_levels)?;
        count("corr_radius", 0, 32, self.corr_radius)?;
        count("stride", 1, 64, self.stride)?;
        count("iters", 1, 64, self.iters)?;
        count("depth", 1, 64, self.depth)?;
        count("num_virtual_tracks", 1, 4096, self.num_virtual_tracks)?;
        let real = |field: &str, v: f64| -> anyhow::Result<()> {
            if !(v.is_finite() && v > 0.0 && v <= 1e6) {
                anyhow::bail!(
                    "model config track_head.{field}: {v} must be a positive finite number up to 1e6"
                );
            }
            Ok(())
        };
        real("mlp_ratio", self.mlp_ratio)?;
        real("max_scale", self.max_scale)?;
        Ok(())
    }
}

/// Names accepted by [`ModelConfig::preset`].
pub const PRESETS: &[&str] = &["vggt-1b", "dept3r-1b", "tiny", "tiny-track", "dept3r-tiny"];

impl ModelConfig {
    /// VGGT-1B as released (`facebook/VGGT-1B`).
    pub fn vggt_1b() -> Self {
        Self {
            img_size: 518,
            patch_size: 14,
            embed_dim: 1024,
            num_register_tokens: 4,
            patch_embed: VitConfig {
                depth: 24,
                num_heads: 16,
                mlp_ratio: 4.0,
            },
            aggregator: AggregatorConfig {
                depth: 24,
                num_heads: 16,
                mlp_ratio: 4.0,
                rope_freq: 100.0,
            },
            camera_head: CameraHeadConfig {
                trunk_depth: 4,
                num_heads: 16,
                mlp_ratio: 4.0,
                iterations: 4,
            },
            dpt: DptConfig {
                features: 256,
                out_channels: [256, 512, 1024, 1024],
                intermediate_layer_idx: [4, 11, 17, 23],
            },
            motion_head: false,
            intrinsic_embed: false,
            query_embed: false,
            track_head: Some(TrackHeadConfig::vggt_1b()),
        }
    }

    /// VGGT-1B plus the three DePT3R additions.
    pub fn dept3r_1b() -> Self {
        Self::vggt_1b().with_dept3r_additions()
    }

    /// The same network with the three DePT3R additions on: the motion head and the intrinsic
    /// and query embeddings.
    pub fn with_dept3r_additions(self) -> Self {
        Self {
            motion_head: true,
            intrinsic_embed: true,
            query_embed: true,
            ..self
        }
    }

    /// The golden fixture's model (`tiny_a`): E = 128, 2 blocks everywhere, DPT features 32.
    pub fn tiny() -> Self {
        Self {
            img_size: 70,
            patch_size: 14,
            embed_dim: 128,
            num_register_tokens: 4,
            patch_embed: VitConfig {
                depth: 2,
                num_heads: 2,
                mlp_ratio: 4.0,
            },
            aggregator: AggregatorConfig {
                depth: 2,
                num_heads: 2,
                mlp_ratio: 4.0,
                rope_freq: 100.0,
            },
            camera_head: CameraHeadConfig {
                trunk_depth: 2,
                num_heads: 2,
                mlp_ratio: 4.0,
                iterations: 4,
            },
            dpt: DptConfig {
                features: 32,
                out_channels: [16, 32, 64, 64],
                intermediate_layer_idx: [0, 0, 1, 1],
            },
            motion_head: false,
            intrinsic_embed: false,
            query_embed: false,
            track_head: None,
        }
    }

    /// The `vggt_track_a` fixture's model: `tiny` at `img_size` 154 with a track head.
    pub fn tiny_track() -> Self {
        Self {
            img_size: 154,
            track_head: Some(TrackHeadConfig::tiny()),
            ..Self::tiny()
        }
    }

    /// The bundled demo model's size (trained on synthetic scenes on 2 CPU cores): E = 128,
    /// 3 ViT blocks, 4 alternating-attention levels, DPT features 32, all DePT3R additions.
    pub fn dept3r_tiny() -> Self {
        Self {
            img_size: 224,
            patch_size: 14,
            embed_dim: 128,
            num_register_tokens: 4,
            patch_embed: VitConfig {
                depth: 3,
                num_heads: 4,
                mlp_ratio: 4.0,
            },
            aggregator: AggregatorConfig {
                depth: 4,
                num_heads: 4,
                mlp_ratio: 4.0,
                rope_freq: 100.0,
            },
            camera_head: CameraHeadConfig {
                trunk_depth: 2,
                num_heads: 4,
                mlp_ratio: 4.0,
                iterations: 4,
            },
            dpt: DptConfig {
                features: 32,
                out_channels: [32, 64, 96, 128],
                intermediate_layer_idx: [0, 1, 2, 3],
            },
            motion_head: true,
            intrinsic_embed: true,
            query_embed: true,
            track_head: None,
        }
    }

    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "vggt-1b" | "vggt_1b" | "VGGT-1B" => Some(Self::vggt_1b()),
            "dept3r-1b" | "dept3r_1b" => Some(Self::dept3r_1b()),
            "tiny" | "tiny_a" => Some(Self::tiny()),
            "tiny-track" | "tiny_track" | "vggt_track_a" => Some(Self::tiny_track()),
            "dept3r-tiny" | "dept3r_tiny" => Some(Self::dept3r_tiny()),
            _ => None,
        }
    }

    /// A preset name or the path of a JSON file.
    pub fn from_name_or_path(spec: &str) -> anyhow::Result<Self> {
        if let Some(c) = Self::preset(spec) {
            return Ok(c);
        }
        let path = Path::new(spec);
        if !path.exists() {
            anyhow::bail!(
                "model config {spec:?} is neither a preset ({}) nor an existing file",
                PRESETS.join(", ")
            );
        }
        Self::from_json_file(path)
    }

    pub fn from_json_file(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("cannot read model config {}: {e}", path.display()))?;
        Self::from_json(&text)
            .map_err(|e| anyhow::anyhow!("invalid model config {}: {e}", path.display()))
    }

    pub fn from_json(text: &str) -> anyhow::Result<Self> {
        let c: Self = serde_json::from_str(text)?;
        c.validate()?;
        Ok(c)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("config serialises")
    }

    /// Width of the tokens the heads read (frame and global outputs concatenated).
    pub fn head_dim_in(&self) -> usize {
        2 * self.embed_dim
    }

    /// Aggregator levels the heads read: the DPT layers and the last one (camera head).
    pub fn needed_layers(&self) -> Vec<usize> {
        let mut v: Vec<usize> = self.dpt.intermediate_layer_idx.to_vec();
        if let Some(t) = &self.track_head {
            v.extend_from_slice(&t.intermediate_layer_idx);
        }
        v.push(self.aggregator.depth - 1);
        v.sort_unstable();
        v.dedup();
        v
    }

    /// Checks the relations the network relies on, naming the offending value.
    pub fn validate(&self) -> anyhow::Result<()> {
        self.validate_ranges()?;
        let e = self.embed_dim;
        let check_heads = |what: &str, dim: usize, heads: usize, div: usize| {
            if heads == 0 || !dim.is_multiple_of(heads) || !(dim / heads).is_multiple_of(div) {
                anyhow::bail!(
                    "{what}: width {dim} must split into {heads} heads whose size is a multiple of {div}"
                );
            }
            Ok(())
        };
        if self.patch_size == 0 || !self.img_size.is_multiple_of(self.patch_size) {
            anyhow::bail!(
                "img_size {} must be a positive multiple of patch_size {}",
                self.img_size,
                self.patch_size
            );
        }
        check_heads("patch_embed", e, self.patch_embed.num_heads, 1)?;
        check_heads("aggregator", e, self.aggregator.num_heads, 4)?;
        check_heads("camera_head", 2 * e, self.camera_head.num_heads, 1)?;
        if self.aggregator.depth == 0 || self.patch_embed.depth == 0 {
            anyhow::bail!("aggregator and patch_embed depth must be at least 1");
        }
        if self.camera_head.iterations == 0 {
            anyhow::bail!("camera_head.iterations must be at least 1");
        }
        if let Some(&bad) = self
            .dpt
            .intermediate_layer_idx
            .iter()
            .find(|&&i| i >= self.aggregator.depth)
        {
            anyhow::bail!(
                "dpt.intermediate_layer_idx {bad} is out of range for aggregator depth {}",
                self.aggregator.depth
            );
        }
        if !self.dpt.features.is_multiple_of(8) || self.dpt.features < 8 {
            anyhow::bail!(
                "dpt.features {} must be a multiple of 8 (the UV embedding needs features/2 divisible by 4)",
                self.dpt.features
            );
        }
        if let Some(&bad) = self
            .dpt
            .out_channels
            .iter()
            .find(|&&c| c % 4 != 0 || c == 0)
        {
            anyhow::bail!("dpt.out_channels entry {bad} must be a positive multiple of 4");
        }
        if let Some(t) = &self.track_head {
            t.validate(self.aggregator.depth)?;
        }
        Ok(())
    }

    /// Each size, count and ratio on its own: positive, finite and small enough to build. The
    /// bounds are far above VGGT-1B's; they keep a typo (a depth of 10^9, a rope_freq of 0,
    /// which makes every rotation NaN) from building a network that never returns or computes
    /// nonsense.
    fn validate_ranges(&self) -> anyhow::Result<()> {
        use crate::ranges::{Count, Real, CAMERA_ITERATIONS, INPUT_WIDTH};
        let count = |field: &str, min: u64, max: u64, v: usize| -> anyhow::Result<()> {
            let c = Count {
                what: "value",
                min,
                max,
                multiple_of: 1,
                why: "what the network can be built with",
            };
            c.check_usize(v)
                .map(|_| ())
                .map_err(|e| anyhow::anyhow!("model config {field}: {e}"))
        };
        let real = |field: &str, v: f64, max: f64| -> anyhow::Result<()> {
            // The smallest positive value, not 0: both are divisors or bases of a power.
            let r = Real {
                what: "value",
                min: f64::MIN_POSITIVE,
                max,
                why: "a positive finite number",
            };
            r.check(v)
                .map(|_| ())
                .map_err(|e| anyhow::anyhow!("model config {field}: {e}"))
        };
        count("img_size", 1, INPUT_WIDTH.max, self.img_size)?;
        count("patch_size", 1, 64, self.patch_size)?;
        count("embed_dim", 1, 16384, self.embed_dim)?;
        count("num_register_tokens", 0, 64, self.num_register_tokens)?;
        count("patch_embed.depth", 1, 256, self.patch_embed.depth)?;
        count("patch_embed.num_heads", 1, 1024, self.patch_embed.num_heads)?;
        real("patch_embed.mlp_ratio", self.patch_embed.mlp_ratio, 64.0)?;
        count("aggregator.depth", 1, 256, self.aggregator.depth)?;
        count("aggregator.num_heads", 1, 1024, self.aggregator.num_heads)?;
        real("aggregator.mlp_ratio", self.aggregator.mlp_ratio, 64.0)?;
        real("aggregator.rope_freq", self.aggregator.rope_freq, 1e12)?;
        count(
            "camera_head.trunk_depth",
            1,
            256,
            self.camera_head.trunk_depth,
        )?;
        count("camera_head.num_heads", 1, 1024, self.camera_head.num_heads)?;
        real("camera_head.mlp_ratio", self.camera_head.mlp_ratio, 64.0)?;
        CAMERA_ITERATIONS
            .check_usize(self.camera_head.iterations)
            .map_err(|e| anyhow::anyhow!("model config camera_head.iterations: {e}"))?;
        count("dpt.features", 8, 4096, self.dpt.features)?;
        for (i, &c) in self.dpt.out_channels.iter().enumerate() {
            count(&format!("dpt.out_channels[{i}]"), 4, 16384, c)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixture_json_loads_as_is() {
        let text = r#"{"img_size": 70, "patch_size": 14, "embed_dim": 128, "num_register_tokens": 4,
 "patch_embed": {"depth": 2, "num_heads": 2, "mlp_ratio": 4.0},
 "aggregator": {"depth": 2, "num_heads": 2, "mlp_ratio": 4.0, "rope_freq": 100.0},
 "camera_head": {"trunk_depth": 2, "num_heads": 2, "mlp_ratio": 4.0, "iterations": 4},
 "dpt": {"features": 32, "out_channels": [16, 32, 64, 64], "intermediate_layer_idx": [0, 0, 1, 1]},
 "motion_head": false, "intrinsic_embed": false, "query_embed": false}"#;
        let c = ModelConfig::from_json(text).unwrap();
        assert_eq!(c, ModelConfig::tiny());
        let back = ModelConfig::from_json(&c.to_json()).unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn presets_are_valid_and_distinct() {
        for p in PRESETS {
            ModelConfig::preset(p).unwrap().validate().unwrap();
        }
        assert!(ModelConfig::dept3r_1b().motion_head);
        assert!(!ModelConfig::vggt_1b().motion_head);
        assert_eq!(ModelConfig::vggt_1b().needed_layers(), vec![4, 11, 17, 23]);
    }

    fn tiny_json_with(edit: impl FnOnce(&mut serde_json::Value)) -> String {
        let mut v: serde_json::Value =
            serde_json::from_str(&ModelConfig::tiny().to_json()).unwrap();
        edit(&mut v);
        v.to_string()
    }

    #[test]
    fn unknown_fields_are_rejected_naming_them() {
        let text = tiny_json_with(|v| v["embed_dims"] = 128.into());
        let e = format!("{:#}", ModelConfig::from_json(&text).unwrap_err());
        assert!(e.contains("unknown field `embed_dims`"), "{e}");
        let text = tiny_json_with(|v| v["aggregator"]["rope_frequency"] = 100.0.into());
        let e = format!("{:#}", ModelConfig::from_json(&text).unwrap_err());
        assert!(e.contains("unknown field `rope_frequency`"), "{e}");
    }

    #[test]
    fn rope_freq_must_be_positive_and_finite() {
        for bad in [0.0, -1.0] {
            let text = tiny_json_with(|v| v["aggregator"]["rope_freq"] = bad.into());
            let e = format!("{:#}", ModelConfig::from_json(&text).unwrap_err());
            assert!(
                e.contains("aggregator.rope_freq") && e.contains("positive"),
                "{bad}: {e}"
            );
        }
        let mut c = ModelConfig::tiny();
        c.aggregator.rope_freq = f64::NAN;
        let e = c.validate().unwrap_err().to_string();
        assert!(
            e.contains("aggregator.rope_freq") && e.contains("NaN"),
            "{e}"
        );
    }

    #[test]
    fn sizes_and_counts_are_bounded_naming_the_field() {
        let text = tiny_json_with(|v| v["camera_head"]["iterations"] = 1_000_000_000u64.into());
        let e = format!("{:#}", ModelConfig::from_json(&text).unwrap_err());
        assert!(
            e.contains("camera_head.iterations") && e.contains("1..=64"),
            "{e}"
        );
        let mut c = ModelConfig::tiny();
        c.embed_dim = 0;
        let e = c.validate().unwrap_err().to_string();
        assert!(
            e.contains("embed_dim 0") || e.contains("embed_dim: value 0"),
            "{e}"
        );
        let mut c = ModelConfig::tiny();
        c.patch_embed.mlp_ratio = f64::INFINITY;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("patch_embed.mlp_ratio"), "{e}");
        let mut c = ModelConfig::tiny();
        c.aggregator.num_heads = 3;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("aggregator") && e.contains("3 heads"), "{e}");
    }

    #[test]
    fn bad_configs_name_the_value() {
        let mut c = ModelConfig::tiny();
        c.dpt.intermediate_layer_idx = [0, 0, 1, 5];
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains('5'), "{e}");
        let e = ModelConfig::from_name_or_path("no-such-preset")
            .unwrap_err()
            .to_string();
        assert!(e.contains("no-such-preset"), "{e}");
    }
}
