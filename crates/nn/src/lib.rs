//! checkvla-nn (skeleton; see the crate's issue).
