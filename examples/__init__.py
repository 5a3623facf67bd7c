"""Worked examples of torch_mpcrl on systems that are not in the paper."""
