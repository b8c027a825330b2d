"""dtxd: DTXNET dynamic task control of a flexible arm drumming a Wadaiko, as a daemon."""

__version__ = "0.1.0"
