# PLACEHOLDER owned by the refine-stage helper.
name: cosine
