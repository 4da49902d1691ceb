//! Every environment by name.
