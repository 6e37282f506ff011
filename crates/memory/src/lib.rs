//! checkvla-memory (skeleton; see the crate's issue).
