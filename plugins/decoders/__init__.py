"""Built-in decoder plugins: one module, one ``Decoder`` subclass, one hookimpl each (paper appendix A.7)."""
