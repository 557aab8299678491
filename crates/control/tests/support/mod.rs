pub mod tip_sim;
