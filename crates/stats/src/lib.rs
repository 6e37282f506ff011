//! checkvla-stats (skeleton; see the crate's issue).
