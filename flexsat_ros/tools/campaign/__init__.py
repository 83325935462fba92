"""`flexsat campaign`: dispersion campaigns of the closed loop (spec, engine, store, summary, figures)."""
