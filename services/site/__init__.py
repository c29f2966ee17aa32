"""The site layer: composes the services into one site (processes, demos, an in-process plan source).

It sits above every service and may import any of them; no service imports it (motion names
`local_plan_source` only in a settings string).
"""
