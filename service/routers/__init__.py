"""HTTP routers: lighting (estimate), edits (render), health (healthz, model card)."""
