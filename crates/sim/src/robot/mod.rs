//! Simulated arms, energy switch and clock (being built, issue 3).
