"""The base SceneScript grammar, shipped as package data (sslang.grammar)."""
