"""The label stages of paper Sec. III-A, one concern a module: disparity (SGBM, PSMNet), depth band and
back-projection, initial guess, registration (ICP backends) with its config, image normals, the quality
gate, flow (eqs. 6-7), the consistency checks, and the moving mask (movers)."""
