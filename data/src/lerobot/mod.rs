//! LeRobot datasets. Codebase v2.0 and v2.1: one parquet table and one video per stream per
//! episode, with JSON metadata under `meta/`. Codebase v3.0: episodes concatenated into shared
//! parquet and MP4 files, located by the parquet tables under `meta/episodes/`.

mod dataset;
mod info;
mod meta;
mod meta_v3;
mod shared_files;
mod table;
mod writer;

pub use dataset::{
    ACTION, EPISODE_INDEX, Episode, FRAME_INDEX, INDEX, LeRobotDataset, STATE, TASK_INDEX,
    TIMESTAMP, TIMESTAMP_TOLERANCE_S, align_frames,
};
pub use info::{Feature, Info, SUPPORTED_VERSIONS, fill_template};
pub use meta::{EpisodeMeta, EpisodeStats, FeatureStats, Modality, Slice, TaskMeta};
pub use meta_v3::{EpisodeLocation, VideoSpan};
pub use table::{Column, Table, TableWriter};
pub use writer::{DatasetSpec, DatasetWriter, EpisodeData, Version};
