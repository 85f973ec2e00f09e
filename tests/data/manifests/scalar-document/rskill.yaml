# Invalid on purpose: a bare string.
just a string
