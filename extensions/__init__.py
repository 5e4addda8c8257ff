"""Extensions of the SceneScript language shipped with sslang.

One .lark declaration each, and an optional .py module beside it (geometry, sampler).
"""
