base: &b [1, 2]
name: {<<: *b}
