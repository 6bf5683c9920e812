//! LeRobot datasets, codebase v2.0 and v2.1: one parquet table and one video per stream per
//! episode, with JSON metadata under `meta/`.

mod dataset;
mod info;
mod meta;
mod table;
mod writer;

pub use dataset::{
    ACTION, EPISODE_INDEX, Episode, FRAME_INDEX, INDEX, LeRobotDataset, STATE, TASK_INDEX,
    TIMESTAMP, TIMESTAMP_TOLERANCE_S, align_frames,
};
pub use info::{Feature, Info, SUPPORTED_VERSIONS, fill_template};
pub use meta::{EpisodeMeta, EpisodeStats, FeatureStats, Modality, Slice, TaskMeta};
pub use table::{Column, Table};
pub use writer::{DatasetSpec, DatasetWriter, EpisodeData, Version};
