//! Graph language.
