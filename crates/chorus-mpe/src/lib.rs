//! Particle worlds (multi-agent particle environments).
