//! MACT agent (burn): placeholder until the agent issues land.
