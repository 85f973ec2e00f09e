# Invalid on purpose: comments only, no document.
