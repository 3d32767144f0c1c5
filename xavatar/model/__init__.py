"""The X-Avatar model: canonical geometry/texture fields, skinning fields and the deformer."""
