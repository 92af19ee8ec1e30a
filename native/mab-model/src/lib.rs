//! The MAB network (being written).
