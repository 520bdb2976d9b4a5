"""Vehicle profiles (YAML with units and sources) and the tools that fit them from measurements."""
