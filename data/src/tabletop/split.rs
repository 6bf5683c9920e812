//! The benchmark's splits: one in-distribution pair and four out-of-distribution axes.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Split {
    /// Seen colours, shapes, textures and object–container pairs.
    #[serde(rename = "train")]
    Train,
    /// Same distribution as `train`, different episodes.
    #[serde(rename = "test")]
    Test,
    /// The target object has a colour never seen in training (cyan, pink).
    #[serde(rename = "unseen-colour")]
    UnseenColour,
    /// The table has a texture never seen in training (checker, marble).
    #[serde(rename = "unseen-texture")]
    UnseenTexture,
    /// The target object has a shape never seen in training (hexagon, cross).
    #[serde(rename = "unseen-shape")]
    UnseenShape,
    /// Pick-and-place with an (object colour, container colour) pair held out of training.
    #[serde(rename = "unseen-combo")]
    UnseenCombo,
}

impl Split {
    pub const ALL: [Split; 6] = [
        Split::Train,
        Split::Test,
        Split::UnseenColour,
        Split::UnseenTexture,
        Split::UnseenShape,
        Split::UnseenCombo,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Test => "test",
            Split::UnseenColour => "unseen-colour",
            Split::UnseenTexture => "unseen-texture",
            Split::UnseenShape => "unseen-shape",
            Split::UnseenCombo => "unseen-combo",
        }
    }

    pub fn parse(name: &str) -> Result<Split, String> {
        Split::ALL
            .into_iter()
            .find(|s| s.name() == name || (name == "unseen-color" && *s == Split::UnseenColour))
            .ok_or_else(|| {
                let names: Vec<&str> = Split::ALL.iter().map(|s| s.name()).collect();
                format!("unknown split `{name}`: expected one of {names:?}")
            })
    }
}
