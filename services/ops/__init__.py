"""The site's one REST API and dashboard page over every gantry (port 8100).

It finds gantries by their Zenoh liveliness tokens, learns each service's HTTP address from its
``…/<service>/http`` queryable, follows motion state, plans and models on Zenoh and each motion's
event stream over HTTP, and talks to the other services only through HTTP, Zenoh and `shared`
types (the import contracts of pyproject.toml keep it so).
"""
