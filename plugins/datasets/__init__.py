"""Built-in dataset plugins: adapters from a dataset's own files to predzoo's ``SceneSample``."""
