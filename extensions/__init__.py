"""Extensions of the SceneScript language shipped with sslang: one .lark declaration each, and an optional .py module beside it."""
