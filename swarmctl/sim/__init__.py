"""The offline simulator: the paper's LTI plant integrated with a fixed step."""
