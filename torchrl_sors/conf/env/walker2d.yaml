# @package env
name: walker2d
id: Walker2d-v5
delay: 20
