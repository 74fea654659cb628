"""Rendered scenes with exact geometry: the test and benchmark scenes (`session.render_session`), their
meshes and motion (`scene`), procedural texture and shading (`texture`) and the reference clouds cast from
the same rays (`gt`)."""
