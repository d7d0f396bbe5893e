//! `rt-config/scene.toml: the rendered world, and the core scene parameters`.

use serde::Deserialize;

use nalgebra::Vector3;

use super::{Checker, ConfigError, Validate};
use crate::core::render::{Light, Prop, SceneParams};

/// The rendered world: target plane with the blue block, props, textured room, light.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SceneConfig {
    /// Distance of the target plane beyond the tip of the straight robot.
    pub target_distance_mm: f64,
    /// Edge of the blue square block (its top-face corners are the IBVS features).
    pub block_size_mm: f64,
    pub block_height_mm: f64,
    /// Walls stand this far from the robot axis; the ceiling is at the robot base.
    pub room_half_width_mm: f64,
    /// Seed of the procedural textures (part of the scene, not of a run).
    pub texture_seed: u64,
    /// Supersampling grid (n x n rays) on pixels that straddle an edge.
    pub edge_supersampling: u32,
    pub light: LightConfig,
    /// Grey boxes on the target plane that cast shadows and give DLBVS content.
    #[serde(default)]
    pub props: Vec<PropConfig>,
}

/// Point light with cast shadows plus an ambient term.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LightConfig {
    /// Position in the base frame (z along the straight robot, from the base).
    pub position_mm: [f64; 3],
    /// Diffuse intensity of the point light (0 = off).
    pub intensity: f64,
    /// Ambient level.
    pub ambient: f64,
}

/// An axis-aligned box standing on the target plane.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PropConfig {
    pub center_mm: [f64; 2],
    pub size_mm: [f64; 3],
    /// Albedo, each channel 0..1 (blue may not dominate: blue is reserved for the block).
    pub color: [f64; 3],
}

/// The renderer culls boxes with a 32-bit mask: the block plus at most 31 props.
pub const MAX_PROPS: usize = 31;

impl Validate for LightConfig {
    fn validate(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        for (i, v) in self.position_mm.iter().enumerate() {
            c.range(&format!("light.position_mm[{i}]"), *v, -10_000.0, 10_000.0)?;
        }
        c.range("light.intensity", self.intensity, 0.0, 4.0)?;
        c.range("light.ambient", self.ambient, 0.0, 2.0)
    }
}

impl Validate for SceneConfig {
    fn validate(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        c.range("target_distance_mm", self.target_distance_mm, 20.0, 2000.0)?;
        c.range("block_size_mm", self.block_size_mm, 5.0, 500.0)?;
        c.range("block_height_mm", self.block_height_mm, 0.5, 100.0)?;
        if self.block_height_mm >= self.target_distance_mm {
            return Err(c.error(
                "block_height_mm",
                self.block_height_mm,
                "less than target_distance_mm",
            ));
        }
        c.range(
            "room_half_width_mm",
            self.room_half_width_mm,
            100.0,
            10_000.0,
        )?;
        c.range_u64("edge_supersampling", self.edge_supersampling.into(), 1, 8)?;
        self.light.validate(c)?;
        if self.props.len() > MAX_PROPS {
            return Err(c.error(
                "props",
                format!("{} entries", self.props.len()),
                format!("at most {MAX_PROPS} props"),
            ));
        }
        for (i, p) in self.props.iter().enumerate() {
            for k in 0..2 {
                c.range(
                    &format!("props[{i}].center_mm[{k}]"),
                    p.center_mm[k],
                    -self.room_half_width_mm,
                    self.room_half_width_mm,
                )?;
            }
            for k in 0..3 {
                c.range(
                    &format!("props[{i}].size_mm[{k}]"),
                    p.size_mm[k],
                    1.0,
                    1000.0,
                )?;
                c.range(&format!("props[{i}].color[{k}]"), p.color[k], 0.0, 1.0)?;
            }
            if p.color[2] > 0.5 * (p.color[0] + p.color[1]) {
                return Err(c.error(
                    &format!("props[{i}].color"),
                    format!("{:?}", p.color),
                    "blue <= mean(red, green): blue is reserved for the feature block",
                ));
            }
        }
        Ok(())
    }
}

impl From<&SceneConfig> for SceneParams {
    fn from(cfg: &SceneConfig) -> Self {
        Self {
            target_distance_mm: cfg.target_distance_mm,
            block_size_mm: cfg.block_size_mm,
            block_height_mm: cfg.block_height_mm,
            room_half_width_mm: cfg.room_half_width_mm,
            texture_seed: cfg.texture_seed,
            edge_supersampling: cfg.edge_supersampling,
            props: cfg
                .props
                .iter()
                .map(|p| Prop {
                    center_mm: p.center_mm,
                    size_mm: p.size_mm,
                    color: p.color,
                })
                .collect(),
        }
    }
}

impl From<&LightConfig> for Light {
    fn from(cfg: &LightConfig) -> Self {
        Self {
            position_mm: Vector3::from(cfg.position_mm),
            intensity: cfg.intensity,
            ambient: cfg.ambient,
        }
    }
}
