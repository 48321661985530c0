# The full recipe: the pipeline config's own defaults, nothing changed (the results log's figures come
# from it unless a page names another preset).
{}
