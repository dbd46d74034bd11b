"""The timing service: measures t_dip, t_trans and frame-to-field latency (ARCHITECTURE §5)."""
