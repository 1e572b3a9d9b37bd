"""Feature models: the dense-descriptor interface, encoders, DPT head, NOC head, variants."""
