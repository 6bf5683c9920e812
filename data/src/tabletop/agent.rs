//! The two embodiments of the benchmark behind one interface: both turn an effector pose into
//! their own state/action vector and back, and draw themselves.

use serde::{Deserialize, Serialize};

use super::hand::{self, Hand};
use super::humanoid::{self, Arm};
use super::physics::Effector;
use super::raster::Canvas;
use crate::embodiment::{TABLETOP_HUMAN, TABLETOP_HUMANOID};
use crate::rng::Rng;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kind {
    Human,
    Humanoid,
}

impl Kind {
    pub fn parse(name: &str) -> Result<Kind, String> {
        match name {
            "human" | TABLETOP_HUMAN => Ok(Kind::Human),
            "humanoid" | TABLETOP_HUMANOID => Ok(Kind::Humanoid),
            _ => Err(format!(
                "unknown tabletop embodiment `{name}`: expected `human` or `humanoid`"
            )),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Kind::Human => "human",
            Kind::Humanoid => "humanoid",
        }
    }

    /// The registry name of this embodiment.
    pub fn embodiment(self) -> &'static str {
        match self {
            Kind::Human => TABLETOP_HUMAN,
            Kind::Humanoid => TABLETOP_HUMANOID,
        }
    }

    pub fn dim(self) -> usize {
        match self {
            Kind::Human => hand::DIM,
            Kind::Humanoid => humanoid::DIM,
        }
    }

    pub fn other(self) -> Kind {
        match self {
            Kind::Human => Kind::Humanoid,
            Kind::Humanoid => Kind::Human,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum Agent {
    Human(Hand),
    Humanoid(Arm),
}

impl Agent {
    /// The agent of one episode; `rng` only decides appearance (skin, sleeve, finger habits),
    /// never anything that moves objects.
    pub fn new(kind: Kind, table_width: f64, rng: &mut Rng) -> Agent {
        match kind {
            Kind::Humanoid => Agent::Humanoid(Arm::for_table(table_width)),
            Kind::Human => {
                const SKINS: [[f32; 3]; 4] = [
                    [241.0, 194.0, 160.0],
                    [224.0, 172.0, 130.0],
                    [176.0, 122.0, 84.0],
                    [120.0, 80.0, 56.0],
                ];
                const SLEEVES: [[f32; 3]; 4] = [
                    [40.0, 60.0, 110.0],
                    [150.0, 40.0, 45.0],
                    [60.0, 60.0, 60.0],
                    [230.0, 230.0, 225.0],
                ];
                let mut bias = [0.0; 5];
                for b in &mut bias {
                    *b = rng.range(-0.1, 0.1);
                }
                let mean = bias.iter().sum::<f64>() / 5.0;
                bias.iter_mut().for_each(|b| *b -= mean);
                Agent::Human(Hand {
                    finger_bias: bias,
                    skin: *rng.pick(&SKINS),
                    sleeve: *rng.pick(&SLEEVES),
                })
            }
        }
    }

    pub fn kind(&self) -> Kind {
        match self {
            Agent::Human(_) => Kind::Human,
            Agent::Humanoid(_) => Kind::Humanoid,
        }
    }

    /// The state (and action) vector that puts the effector at `e`.
    pub fn vector(&self, e: &Effector) -> Vec<f32> {
        match self {
            Agent::Human(h) => h.vector(e).to_vec(),
            Agent::Humanoid(a) => a.joints(e).to_vec(),
        }
    }

    /// Where a state vector puts the effector.
    pub fn effector(&self, v: &[f32]) -> Effector {
        match self {
            Agent::Human(_) => Hand::effector(v),
            Agent::Humanoid(a) => a.pose(v).effector,
        }
    }

    pub fn render(&self, canvas: &mut Canvas, v: &[f32], px: f32) {
        match self {
            Agent::Human(h) => h.render(canvas, v, px),
            Agent::Humanoid(a) => a.render(canvas, v, px),
        }
    }
}
