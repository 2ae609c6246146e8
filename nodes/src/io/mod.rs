//! Scene loaders, readers and writers.
