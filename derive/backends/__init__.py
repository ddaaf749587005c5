"""Code-generation backends: each turns a :class:`derive.lagrange.Derived` into files of one kind."""
