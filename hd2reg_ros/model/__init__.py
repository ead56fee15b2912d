"""HD2Reg network, its building blocks and its training losses."""
