//! The DePT3R network (VGGT + motion head, query and intrinsic embeddings) in candle.
