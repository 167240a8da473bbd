//! Training the flow on demonstrations with candle (AdamW), and the loss candidates.
