//! Placeholder: this crate is not implemented yet (see the project's open issues).
