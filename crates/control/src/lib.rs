//! checkvla-control (skeleton; see the crate's issue).
