"""Scaled APC on images (paper Sec. II-C, Fig. 3-4), end to end: the frames dataset format (`frames`), the model
(`model`), its trainer on the shared run loop (`training`), its evaluation (`evaluation`) and the CLI glue
(`cli`). Its episodes are collected by collect.py, like every other source; its environments live in envs/
(`egocentric`, `homes`)."""
