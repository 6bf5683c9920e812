//! burn modules of WM-UniT: shared blocks (`nn`), the UniT tokenizer (`unit`), the world model (`wm`).

pub mod canonical_safetensors;
pub mod distributed;
pub mod nn;
pub mod unit;
pub mod wm;
