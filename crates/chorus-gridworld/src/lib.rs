//! Grid worlds: the climbing grid game and Predator-Prey.
