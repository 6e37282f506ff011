//! checkvla-verifier (skeleton; see the crate's issue).
