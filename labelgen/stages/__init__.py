"""The label stages of paper Sec. III-A, one module each: disparity (SGBM, PSMNet), depth band and
back-projection, initial guess, registration (ICP backends and quality gate), flow labels."""
