//! checkvla-policy (skeleton; see the crate's issue).
