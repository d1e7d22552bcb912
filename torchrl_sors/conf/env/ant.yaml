# @package env
name: ant
id: Ant-v5
delay: 20
